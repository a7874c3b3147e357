"""Simulation: simulated sessions (`simulator`), an emulated ADIS16405 on a serial port
(`emulator`) and the paper reproduction behind `jaxcal demo` (`demo`)."""
