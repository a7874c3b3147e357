"""The traced core: the sensor error model, the compressed problem, the engines, the
diagnostics computed inside a solve, and small linear algebra. Pure JAX functions of
(parameters, data); nothing here does I/O, and nothing here imports from the layers above
(`jaxcal.files`, `jaxcal.apps`, `jaxcal.device`, `jaxcal.sim`; `tests/test_layers.py`)."""
