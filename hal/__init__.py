"""The hardware abstraction layer: the axis interface, errors and fault codes, the strict config loader."""
