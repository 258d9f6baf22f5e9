"""The emulated friction stage: in process (`sim` axis) and as devices (`nctf emulate`)."""
