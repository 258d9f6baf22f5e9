"""The controller library: laws, loop, real-time clock, service, design procedure, study (docs/architecture.md)."""
