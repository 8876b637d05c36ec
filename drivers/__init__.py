"""I/O and device state machines: transports, the Xbus Master and coil drivers, the recorder, and the
simulated devices that speak the real protocols on a pty. Imports firmware_protocol, never tracker."""
