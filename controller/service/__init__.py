"""The real-time controller service: core and front-end processes, the wire protocol, authentication, the client."""
