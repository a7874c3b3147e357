"""The device: the ADIS16405's registers and burst (`adis16405`), the serial bridges
(`bridges`) and recording from a port (`recording`). No JAX here: a recorder starts fast."""
