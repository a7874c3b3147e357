"""The device: the ADIS16405's registers, burst decoding and plausibility (`adis16405`);
the serial bridges (`bridges`, which gathers `usb_iss`, `stream`, `ascii` and their common
`port`); recording (`recording`), static positions (`positions`) and stillness
(`stillness`). No JAX here: a recorder starts fast (only `positions.coverage` loads it)."""
