"""The real devices behind the `hw` axis: laser interferometer and CiA 402 VCM amplifier."""
