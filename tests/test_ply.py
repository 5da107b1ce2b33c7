"""PLY export: the standard 3DGS field layout (checked with plyfile, an independent
reader), pre-activation values, round trip, and identical renders after reading back."""

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxrig.gaussians import Gaussians
from jaxrig.io.ply import PlyError, ply_property_names, read_ply, write_ply


def _gaussians(n=40, cap=64, degree=1, seed=0):
    rng = np.random.default_rng(seed)
    m = (degree + 1) ** 2
    alive = np.zeros(cap, bool)
    alive[rng.choice(cap, n, replace=False)] = True
    return Gaussians(
        means=jnp.asarray(rng.normal(size=(cap, 3)) * 0.5 + [0, 0, 4], jnp.float32),
        log_scales=jnp.asarray(rng.uniform(-3, -1.5, (cap, 3)), jnp.float32),
        quats=jnp.asarray(rng.normal(size=(cap, 4)), jnp.float32),
        opacity_logits=jnp.asarray(rng.normal(size=cap), jnp.float32),
        sh=jnp.asarray(rng.normal(size=(cap, m, 3)) * 0.3, jnp.float32),
        alive=jnp.asarray(alive),
    )


def test_field_layout_with_plyfile(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    g = _gaussians(degree=2)
    path = tmp_path / "pc.ply"
    n = write_ply(path, g)
    assert n == 40
    ply = plyfile.PlyData.read(str(path))
    assert ply.text is False and ply.byte_order == "<"
    v = ply["vertex"]
    names = [p.name for p in v.properties]
    expected = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                + [f"f_rest_{i}" for i in range(3 * 8)]
                + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2",
                   "rot_3"])
    assert names == expected == ply_property_names(2)
    assert all(p.val_dtype in ("f4", "float32", "float") for p in v.properties)
    assert v.count == 40
    alive = np.asarray(g.alive)
    sh = np.asarray(g.sh)[alive]
    np.testing.assert_array_equal(v["x"], np.asarray(g.means)[alive, 0])
    np.testing.assert_array_equal(v["nx"], 0)
    # pre-activation values: logit opacity, log scale, quaternion (w, x, y, z)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])),
                               np.asarray(g.opacities())[alive], rtol=1e-6)
    np.testing.assert_allclose(np.exp(v["scale_1"]), np.asarray(g.scales())[alive, 1],
                               rtol=1e-6)
    np.testing.assert_array_equal(v["rot_0"], np.asarray(g.quats)[alive, 0])
    np.testing.assert_array_equal(v["f_dc_2"], sh[:, 0, 2])
    # f_rest channel-major (features_rest.transpose(1, 2).flatten(1)): f_rest_{c*8+j}
    for c in range(3):
        for j in range(8):
            np.testing.assert_array_equal(v[f"f_rest_{c * 8 + j}"], sh[:, 1 + j, c])


def test_round_trip_and_capacity(tmp_path):
    g = _gaussians(degree=1)
    path = tmp_path / "pc.ply"
    write_ply(path, g)
    back = read_ply(path, capacity=128)
    assert back.capacity == 128 and int(back.alive.sum()) == 40
    alive = np.asarray(g.alive)
    for f in ("means", "log_scales", "quats", "opacity_logits", "sh"):
        np.testing.assert_array_equal(np.asarray(getattr(back, f))[:40],
                                      np.asarray(getattr(g, f))[alive])
    with pytest.raises(PlyError, match="capacity"):
        read_ply(path, capacity=10)


def test_ascii_ply_from_another_tool(tmp_path):
    """A hand-written ascii file with another property order (degree 0)."""
    path = tmp_path / "a.ply"
    names = ["rot_0", "rot_1", "rot_2", "rot_3", "x", "y", "z", "opacity", "scale_0",
             "scale_1", "scale_2", "f_dc_0", "f_dc_1", "f_dc_2", "red"]
    rows = [[1, 0, 0, 0, 1, 2, 3, 0.5, -1, -2, -3, 0.1, 0.2, 0.3, 7]]
    path.write_text("ply\nformat ascii 1.0\nelement vertex 1\n"
                    + "".join(f"property float {n}\n" for n in names) + "end_header\n"
                    + " ".join(map(str, rows[0])) + "\n")
    g = read_ply(path)
    np.testing.assert_allclose(np.asarray(g.means)[0], [1, 2, 3])
    np.testing.assert_allclose(np.asarray(g.sh)[0, 0], [0.1, 0.2, 0.3], rtol=1e-6)
    assert g.sh_degree == 0


def test_bad_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply")
    with pytest.raises(PlyError, match="bad.ply"):
        read_ply(bad)
    mesh = tmp_path / "mesh.ply"
    mesh.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                    "property float y\nproperty float z\nend_header\n0 0 0\n")
    with pytest.raises(PlyError, match="missing properties"):
        read_ply(mesh)


def test_read_back_renders_identically(tmp_path):
    from jaxrig.render import render

    g = _gaussians(n=30, cap=32, degree=1, seed=3)
    path = tmp_path / "pc.ply"
    write_ply(path, g)
    back = read_ply(path, capacity=32)
    pose = jaxlie.SE3.identity()
    intr = jnp.array([40.0, 40.0, 24.0, 16.0])
    fn = jax.jit(lambda gg: render(gg, pose, intr, 48, 32).rgb)
    a, b = np.asarray(fn(g)), np.asarray(fn(back))
    assert a.std() > 1e-3  # something visible
    np.testing.assert_allclose(a, b, atol=1e-6)
