"""Simulation: simulated sessions (`simulator`), an emulated ADIS16405 on a serial port
(`emulator`, with its session in `session` and its SPI register model in `spi`) and the
paper reproduction behind `jaxcal demo` (`demo`)."""
