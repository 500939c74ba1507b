"""The jaxtyping annotations hold at run time: the public API, used as documented, is called
under jaxtyping's import hook with beartype (every annotated argument and return value of
`scarajax` checked, shapes included), in a fresh process so the hook sees every import. The
core tour runs by default; the full tour (identification, Monte Carlo, sweeps, the other
controllers) in the slow set."""

import subprocess
import sys
import textwrap

import pytest

HEADER = """
import jax
jax.config.update("jax_enable_x64", True)
from jaxtyping import install_import_hook
with install_import_hook("scarajax", "beartype.beartype"):
    import scarajax as sj
import jax.numpy as jnp
p = sj.default_arm()
a = sj.base_parameters(p)
q = jnp.array([0.3, 0.5]); qd = jnp.array([0.1, -0.2]); qdd = jnp.array([1.0, 2.0])
ref = sj.FourierSeries(q0=jnp.array([0.3, 0.8]), a=jnp.array([[0.4, 0.1], [0.3, -0.2]]),
                       b=jnp.array([[0.0, 0.1], [0.2, 0.0]]), omega=2.0)
ct = sj.ComputedTorque(ref, a, Kp=jnp.array([100.0, 100.0]), Kd=jnp.array([20.0, 20.0]))
"""

CORE = """
sj.forward_kinematics(p, q); sj.jacobian(p, q); sj.jacobian_dot(p, q, qd)
sj.inverse_kinematics(p, jnp.array([0.5, 0.3]))
for m in sj.METHODS:
    sj.inverse_dynamics(p, q, qd, qdd, method=m)
sj.inverse_dynamics(a, q, qd, qdd)
sj.forward_dynamics(p, q, qd, jnp.zeros(2)); sj.mass_matrix(p, q); sj.regressor(q, qd, qd, qdd)
tr = sj.simulate(p, ct, ref(0.0).q, ref(0.0).qd, t1=0.05, dt=1e-3)
sj.tracking_error(tr)
"""

FULL = """
sj.simulate(a, ct, ref(0.0).q, ref(0.0).qd, sj.RunConfig(t1=0.02, dt=1e-3))
sj.trajectory_metrics(tr); sj.TrackingError()(tr); sj.Overshoot()(tr)
trs = sj.simulate_batch(sj.random_arm(jax.random.key(0), (3,)), ct, ref(0.0).q, ref(0.0).qd, t1=0.1, dt=1e-3)
run = sj.simulate(p, ct, ref(0.0).q, ref(0.0).qd, t1=2.0, dt=1e-3, sensor=sj.Sensor(velocity="exact"))
ds = sj.measure(run, jax.random.key(1))
sj.identify(ds, "least_squares")
sj.monte_carlo(ct, p, sj.Uncertainty.all(0.1), 8, jax.random.key(0), t1=0.1, dt=2e-3, progress=False)
sj.sweep(ct, p, {"Kp": [50.0, 100.0]}, t1=0.1, dt=2e-3)
for c in (sj.GravityPD(sj.SetPoint(q), a, Kp=10.0, Kd=2.0), sj.SlidingMode(ref, a, Lambda=5.0, K=1.0),
          sj.Adaptive(ref, a, Lambda=5.0, K_D=10.0, Gamma=1.0)):
    sj.simulate(p, c, q, qd, t1=0.05, dt=1e-3)
sj.linearize(p, q)
"""


# the check's teeth, in the same process (the hook's import is most of its time): a (3,) joint
# vector is refused by the annotation itself
TEETH = """
from jaxtyping import TypeCheckError
try:
    sj.forward_kinematics(p, jnp.zeros(3))
except TypeCheckError:
    print("a wrong shape is refused")
"""


def _tour(tour: str) -> subprocess.CompletedProcess:
    pytest.importorskip("beartype")
    code = HEADER + CORE + (FULL if tour == "full" else "") + "\nprint('annotations hold')\n" + TEETH
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def core_tour():
    return _tour("core")


def test_public_api_satisfies_its_annotations(core_tour):
    assert core_tour.returncode == 0 and "annotations hold" in core_tour.stdout, core_tour.stderr[-3000:]


def test_the_hook_does_reject_a_wrong_shape(core_tour):
    """The check has teeth: a (3,) joint vector is refused by the annotation itself (a
    TypeCheckError, not a shape error of JAX's)."""
    assert "a wrong shape is refused" in core_tour.stdout, core_tour.stderr[-3000:]


@pytest.mark.slow
def test_the_full_tour_satisfies_its_annotations():
    r = _tour("full")
    held = r.returncode == 0 and "annotations hold" in r.stdout and "a wrong shape is refused" in r.stdout
    assert held, r.stderr[-3000:]
