"""Host-side applications on top of the core: `calibrate`, the batch, the posterior, the
comparison of strategies, heading, and the IGRF reference field. They check input once, call
the traced core, and turn its arrays into results."""
