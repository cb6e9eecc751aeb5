"""Sensitivities: autodiff Jacobians and elasticities through the implicit solve,
checked against central differences; fit influence; sharded sweeps equal unsharded ones."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import paper_model

import drumjax as dj
from drumjax import sensitivity as sn

ROOT = Path(__file__).resolve().parents[1]
GRID = dict(nx=16, n_active=4, n_passive=4)


def _base():
    base = paper_model()
    x = sn.base_inputs(base)
    return base, x


ALL_INPUTS = [
    "Lambda[0.5]",
    "u_m_m_s",
    "diffusion_prefactor",
    "percolation_prefactor",
    "rpm",
    "fill",
    "size_ratio",
    "fines_fraction",
    "restitution",
    "friction",
    "e_bar",
]
#: One input of each kind (flow curve, velocity, closure prefactor, drum, material): the
#: default run's check; every input is checked by the slow test.
QUICK_INPUTS = ["Lambda[0.5]", "u_m_m_s", "diffusion_prefactor", "rpm", "size_ratio"]


@pytest.mark.slow
def test_every_input_matches_central_differences():
    base, _ = _base()
    s = sn.sensitivities(base, ALL_INPUTS, options=GRID)
    fd = sn.fd_jacobian(base, ALL_INPUTS, options=GRID)
    scale = np.abs(fd).max(axis=1, keepdims=True)
    assert np.all(np.abs(s["jacobian"] - fd) <= 1e-6 * scale)


def test_jacobian_and_elasticities_match_central_differences():
    base, x = _base()
    names = QUICK_INPUTS
    s = sn.sensitivities(base, names, options=GRID)
    fd = sn.fd_jacobian(base, names, options=GRID)
    # Relative to each output's largest sensitivity (measured agreement: ≤ 1.3e-8).
    scale = np.abs(fd).max(axis=1, keepdims=True)
    assert np.all(np.abs(s["jacobian"] - fd) <= 1e-6 * scale)
    # Elasticity of δ_mid in u_m: from Eq. 10c alone, without the solve.
    i, j = s["outputs"].index("delta_mid_m"), names.index("u_m_m_s")
    assert s["elasticity"][i, j] < 0
    # k_D and k_p do not act on δ: zero sensitivity.
    assert s["jacobian"][i, names.index("diffusion_prefactor")] == 0.0
    # Dimensionless: an elasticity of a ratio is the difference of the elasticities.
    r, a, b = (
        s["outputs"].index(k) for k in ("turnover_ratio", "turnover_small_s", "turnover_large_s")
    )
    np.testing.assert_allclose(
        s["elasticity"][r], s["elasticity"][a] - s["elasticity"][b], atol=1e-8
    )


def test_sweep_without_devices_is_an_error():
    base, _ = _base()
    with pytest.raises(ValueError, match="at least one device"):
        sn.sweep(base, {"fines_fraction": [0.1, 0.2]}, devices=[])


def test_unknown_input_is_an_error():
    base, _ = _base()
    with pytest.raises(ValueError, match="unknown inputs"):
        sn.sensitivities(base, ["omega"], options=GRID)


def test_fit_influence_has_the_gauss_newton_identities():
    from drumjax.fitting import (
        Condition,
        Problem,
        build_parametrisation,
        fit,
        observations_from_tables,
    )
    from drumjax.pept.synthetic import synthetic_profiles

    base, _ = _base()
    m = paper_model()
    m = sn.model_at(base, sn.base_inputs(m), (0.1, 0.3, 0.5, 0.7, 0.9))
    t = synthetic_profiles(m, seed=0)
    obs = observations_from_tables(velocity=t["velocity"], surface=t["surface"], delta=t["delta"])
    par = build_parametrisation([("c", m)])
    prob = Problem(par, (Condition("c", m, obs),))
    r = fit(prob)
    inf = sn.fit_influence(prob, r)
    assert inf["influence"].shape == (len(r.names), prob.n_data)
    # Leverages lie in [0, 1] and sum to the number of parameters.
    assert np.all(inf["leverage"] > -1e-12) and np.all(inf["leverage"] < 1 + 1e-12)
    assert inf["leverage"].sum() == pytest.approx(len(r.names), rel=1e-8)
    # Moving every surface datum up by 1 % moves u_m by about 1 % (the influence is linear).
    k = r.names.index("u_m_m_s")
    surf = np.array([lab[1] == "surface" for lab in inf["labels"]])
    dy = np.zeros(prob.n_data)
    dy[surf] = 0.01 * obs.get("surface").value
    assert 0.0 < inf["influence"][k] @ dy < 0.02 * r.values["u_m_m_s"]


@pytest.mark.slow
def test_sweep_matches_single_calls():
    base, _ = _base()
    cf = np.array([0.1, 0.2, 0.3])
    out = sn.sweep(base, {"fines_fraction": cf, "rpm": [6.0, 9.6, 12.0]}, options=GRID)
    assert out["y"].shape == (3, len(sn.OUTPUTS))
    x = sn.base_inputs(base)
    x.update(fines_fraction=0.3, rpm=12.0)
    single = sn.sensitivities(base, options=GRID, inputs=x)
    np.testing.assert_allclose(out["y"][2], single["y"], rtol=1e-10)
    j = [out["inputs"].index(n) for n in single["inputs"]]
    np.testing.assert_allclose(out["jacobian"][2][:, j], single["jacobian"], rtol=1e-8, atol=1e-12)


SHARDED = r"""
import json, sys
import numpy as np
import jax
import drumjax as dj
from drumjax import sensitivity as sn
base, _ = dj.load_model(sys.argv[1])
cf = np.linspace(0.1, 0.3, 6)
kw = dict(options=dict(nx=16, n_active=4, n_passive=4))
one = sn.sweep(base, {"fines_fraction": cf}, devices=jax.devices()[:1], **kw)
many = sn.sweep(base, {"fines_fraction": cf}, **kw)
print(json.dumps({"devices": len(jax.devices()),
                  "dy": float(np.abs(one["y"] - many["y"]).max()),
                  "dj": float(np.abs(one["jacobian"] - many["jacobian"]).max()),
                  "scale": float(np.abs(one["jacobian"]).max())}))
"""


@pytest.mark.slow
def test_sharded_sweep_equals_unsharded_on_4_host_devices():
    # Slow: 530 s in the default run on 2 cores (two compilations under 4 host devices).
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
        "JAX_PLATFORMS": "cpu",
    }
    cfg = ROOT / "data" / "examples" / "ding2002_9p6rpm.toml"
    p = subprocess.run(
        [sys.executable, "-c", SHARDED, str(cfg)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    assert res["devices"] == 4
    assert res["dy"] <= 1e-12 and res["dj"] <= 1e-10 * res["scale"]


def test_eq22a_claim_turnover_ratio_nearly_independent_of_fines_fraction():
    # The paper: (t_br)_S/(t_br)_L is "almost independent" of C_f0 (Eq. 22a). With the steady
    # solve it changes by 9.8 % over C_f0 = 0.05-0.4 at 9.6 rpm on 32 x 16 (docs/reproduction.md);
    # here, on 16 x 8, over C_f0 = 0.1-0.3.
    base, _ = _base()
    cf = np.array([0.1, 0.2, 0.3])
    out = sn.sweep(base, {"fines_fraction": cf}, options=GRID, gradients=False)
    o = list(out["outputs"])
    ratio = out["y"][:, o.index("turnover_ratio")]
    spread = (ratio.max() - ratio.min()) / ratio.mean()
    assert np.all(np.isfinite(ratio)) and spread < 0.1
    # The peak concentration it is built on does move with C_f0 (elasticity about 0.45).
    peak = out["y"][:, o.index("peak_concentration")]
    assert (peak.max() - peak.min()) / peak.mean() > 2 * spread


DISTRIBUTED = r"""
import json, sys
import numpy as np
import jax
port, pid, nproc, cfg, out = sys.argv[1:6]
if int(nproc) > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(f"127.0.0.1:{port}", int(nproc), int(pid))
import drumjax as dj
from drumjax import sensitivity as sn
base, _ = dj.load_model(cfg)
cf = np.linspace(0.1, 0.3, 5)
res = sn.sweep(base, {"fines_fraction": cf}, options=dict(nx=16, n_active=4, n_passive=4),
               gradients=False)
if int(pid) == 0:
    json.dump({"devices": len(jax.devices()), "processes": jax.process_count(),
               "y": res["y"].tolist()}, open(out, "w"))
"""


@pytest.mark.slow
def test_the_sweep_on_two_local_jax_distributed_processes_equals_one_process(tmp_path):
    """The multi-host path: two processes on 127.0.0.1, one CPU device each, share one sweep
    (5 cases padded to 6, each process solving its 3); process 0 gathers the whole result."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": ""}
    cfg = str(ROOT / "data" / "examples" / "ding2002_9p6rpm.toml")
    outs = [tmp_path / "two.json", tmp_path / "two_1.json", tmp_path / "one.json"]

    def launch(pid, nproc, out):
        cmd = [sys.executable, "-c", DISTRIBUTED, str(port), str(pid), str(nproc), cfg, str(out)]
        return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    procs = [launch(0, 2, outs[0]), launch(1, 2, outs[1])]
    for p in procs:
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err.decode()[-2000:]
    single = launch(0, 1, outs[2])
    _, err = single.communicate(timeout=900)
    assert single.returncode == 0, err.decode()[-2000:]
    two, one = (json.loads(o.read_text()) for o in (outs[0], outs[2]))
    assert two["processes"] == 2 and two["devices"] == 2 and one["devices"] == 1
    np.testing.assert_allclose(two["y"], one["y"], rtol=1e-12, atol=1e-15)


def test_with_a_law_the_rpm_input_carries_u_m_through_it():
    """A [flow] u_m law: the inputs are the law's parameters, and a sweep over rpm moves u_m
    as (ω L²)^b instead of holding it (u_s/ω fixed would leave C unchanged)."""
    from drumjax.transfer import SurfaceVelocityLaw

    base, _ = _base()
    law = SurfaceVelocityLaw(0.1, 0.7)
    x = sn.base_inputs(base, law=law)
    assert "u_m_m_s" not in x and x["u_law_exponent"] == pytest.approx(0.7)
    knots = (0.1, 0.3, 0.5, 0.7, 0.9)
    um = []
    for f in (1.0, 2.0):
        m = sn.model_at(base, {**x, "rpm": f * x["rpm"]}, knots)
        um.append(float(m.flow.surface_velocity_at(m.geometry.half_chord)))
    assert um[1] / um[0] == pytest.approx(2.0**0.7, rel=1e-12)
    assert um[0] == pytest.approx(float(law.u_m(base.geometry, base.flow.omega)), rel=1e-12)


def test_a_law_in_flow_needs_its_parameters(tmp_path):
    text = (ROOT / "data" / "examples" / "ding2002_9p6rpm.toml").read_text()
    text = text.replace(
        'profile = "low_speed"',
        'profile = "surface_velocity"\nsurface_velocity = "law"\nu_law_ref_m_s = 0.1',
    )
    p = tmp_path / "law.toml"
    p.write_text(text)
    with pytest.raises(dj.ConfigError, match="surface_velocity = 'law' needs u_law_exponent"):
        dj.load_model(p)
    p.write_text(text.replace("u_law_ref_m_s = 0.1", "u_law_ref_m_s = 0.1\nu_law_exponent = 0.8"))
    model, _ = dj.load_model(p)
    assert model.flow.surface_floor
