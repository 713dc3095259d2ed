"""ncsverify: Monte Carlo robustness and verification for networked control systems.

The reference case is Căruntu & Lazăr (2012): a CAN-controlled PWA drivetrain whose network
delays are modeled as bounded disturbances and compensated by a robust one-step-ahead MPC.
See ``docs/method.md`` for the equation-by-equation reading the code cites.
"""

__version__ = "0.1.0"
