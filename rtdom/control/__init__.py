"""Feature-space controllers: interface (``base``), FO-GPR, adaptive Jacobian, linear servo.

Pure computation on numpy arrays; nothing here imports the HAL or the transport. Controllers
are built by name with :func:`rtdom.control.registry.make_controller`.
"""
