"""rtdom: real-time learning-based shape control of deformable objects on a dual-arm YuMi."""

__version__ = "0.1.0"
