"""jaxcal is differentiable end to end: derivatives of a heading with respect to every
calibration reading, and a gradient-based choice of calibration attitudes.

    python examples/differentiable.py [--steps 40]

1. Sensitivity. The heading of one reading pair goes through both calibrations
   (`jaxcal.fit`, whose derivative is the implicit-function derivative of the least-squares
   optimum) and the tilt/heading equations. `jax.grad` gives d heading / d reading for
   every one of the 57 calibration positions: which positions the heading leans on.
2. Design. The predicted heading sd of a magnetometer calibration from 12 attitudes (the
   Cramér–Rao bound of its nine parameters, propagated to the heading over a grid of test
   attitudes) is a smooth function of the 36 Euler angles: gradient steps on them lower it.
   A seed for experiment design; the simulator's `rotation` takes JAX arrays for this.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import jaxcal
from jaxcal.apps.heading import attitude_vector
from jaxcal.core import diagnostics, model
from jaxcal.sim.demo import data_file
from jaxcal.sim.simulator import Field, rotation

ap = argparse.ArgumentParser()
ap.add_argument("--steps", type=int, default=40, help="gradient steps of the design (default 40)")
args = ap.parse_args()

# --- 1. sensitivity of a heading to each calibration reading ---------------------------------
acc = jaxcal.read_positions(data_file("adis16405_acc.csv"), "acc").xyz
mag = jaxcal.read_positions(data_file("adis16405_mag.csv"), "mag").xyz
raw_acc, raw_mag = acc[0], mag[0]  # one reading pair to take the heading of


def heading(acc_positions, mag_positions):
    pa = model.from_vector(jaxcal.fit(acc_positions, 1000.0).vector)
    pm = model.from_vector(jaxcal.fit(mag_positions, 481.25).vector)
    return attitude_vector(model.apply(pa, raw_acc), model.apply(pm, raw_mag))[2]


d_acc, d_mag = jax.jit(jax.grad(heading, argnums=(0, 1)))(jnp.asarray(acc), jnp.asarray(mag))
print(f"heading of the first reading pair: {float(heading(acc, mag)):.3f} deg")
for name, d, units in (("ACC", d_acc, "mg"), ("MAG", d_mag, "mG")):
    norms = np.linalg.norm(np.asarray(d), axis=1)
    top = np.argsort(norms)[::-1][:3]
    print(f"  d heading / d {name} position: largest at positions {top.tolist()} "
          f"({', '.join(f'{norms[i]:.2e}' for i in top)} deg/{units}); total {norms.sum():.2e}")

# --- 2. calibration attitudes that lower the predicted heading sd ------------------------------
field = Field(magnitude=481.25, inclination_deg=66.0, declination_deg=0.0)
m_nav = jnp.asarray(field.ned())
truth = jaxcal.simulate(preset="adis16405-table1", sensor="mag", seed=0).truth["mag"]
v_true = model.to_vector(truth)
noise = 0.5  # mG, per axis, of one position
test = rotation(*np.meshgrid(np.arange(0.0, 360.0, 30.0), [-20.0, 0.0, 20.0], [-20.0, 0.0, 20.0], indexing="ij"))
test = jnp.asarray(test.reshape(-1, 3, 3))
gravity_body = jnp.einsum("kji,j->ki", test, jnp.array([0.0, 0.0, -1000.0]))  # specific force, mg
field_body = jnp.einsum("kji,j->ki", test, m_nav)


def predicted_heading_sd(angles):
    """RMS over the test attitudes of the heading sd that the CRB of a calibration from the
    attitudes `angles` (12, 3: yaw, pitch, roll in degrees) predicts."""
    C = rotation(angles[:, 0], angles[:, 1], angles[:, 2])
    y = model.invert(truth, jnp.einsum("kji,j->ki", C, m_nav))  # noise-free readings
    cov = jnp.linalg.inv(diagnostics.crb_information(v_true, y, 481.25, noise))
    raw = model.invert(truth, field_body)

    def psi(v, r, f):
        return attitude_vector(f, model.apply(model.from_vector(v), r))[2]

    g = jax.vmap(jax.grad(psi), in_axes=(None, 0, 0))(v_true, raw, gravity_body)  # (k, 9)
    return jnp.sqrt(jnp.mean(jnp.einsum("ki,ij,kj->k", g, cov, g)))


rng = np.random.default_rng(3)
angles = jnp.asarray(np.column_stack([rng.uniform(0, 360, 12), rng.uniform(-30, 30, 12), rng.uniform(-30, 30, 12)]))
cost_and_grad = jax.jit(jax.value_and_grad(predicted_heading_sd))
before, _ = cost_and_grad(angles)
m = v = jnp.zeros_like(angles)
for t in range(1, args.steps + 1):  # Adam, 5 deg steps at first
    c, g = cost_and_grad(angles)
    m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
    angles = angles - 5.0 * (m / (1 - 0.9**t)) / (jnp.sqrt(v / (1 - 0.999**t)) + 1e-12)
after, _ = cost_and_grad(angles)
print(f"predicted heading sd of a 12-attitude MAG calibration (0.5 mG noise, CRB over {len(test)} test attitudes):")
print(f"  random attitudes {float(before):.4f} deg -> after {args.steps} gradient steps {float(after):.4f} deg "
      f"({float(before / after):.1f}x lower)")
