"""``dualgrasp export``: the grasps YAML field by field, the GLB's boxes, the PLY, the command line, the notebook."""

import numpy as np
import pytest
import trimesh  # a dependency of the project, not an optional one: a missing install fails here
import yaml
from scipy.spatial.transform import Rotation

from dualgrasp_fg.cli import main
from dualgrasp_fg.errors import DualgraspError
from dualgrasp_fg.export import ExportParams, export_model, grasp_frame, grasps_yaml, scene
from dualgrasp_fg.layout import FINGERS
from dualgrasp_fg.model import load_model, save_model


@pytest.fixture(scope="module")
def model():
    from drivers.sim import simulate
    from dualgrasp_fg.pipeline import reconstruct

    rec = simulate("hammer", seed=1, rate=120.0, grasps=4)
    return reconstruct(rec, "svd").model


@pytest.fixture
def model_file(model, tmp_path):
    return save_model(model, tmp_path / "model.json")


def test_the_yaml_round_trips_field_by_field(model, tmp_path):
    path = export_model(model, tmp_path / "grasps.yaml", params=ExportParams(frame_id="hammer"))
    d = yaml.safe_load(path.read_text())
    assert d == grasps_yaml(model, ExportParams(frame_id="hammer"))
    assert (d["format"], d["version"], d["units"], d["quaternion_order"], d["frame_id"]) == (
        "dualgrasp-grasps", 1, "m", "xyzw", "hammer")
    assert d["method"] == "svd" and d["bodies"] == [{"id": b.id, "grasps": list(b.grasps)} for b in model.bodies]
    with_approach = [g for g in model.grasps if g.approach is not None]
    assert len(with_approach) >= 3 and [h["id"] for h in d["grasps"]] == [g.id for g in with_approach]
    assert [s["id"] for s in d["skipped"]] == [g.id for g in model.grasps if g.approach is None]
    for h, g in zip(d["grasps"], with_approach):
        assert (h["body"], h["hand"], h["fingers"]) == (g.body, g.hand_name, list(g.fingers))
        assert h["t_start"] == g.t_start and h["t_end"] == g.t_end
        pose = h["grasp_pose"]
        assert pose["header"]["frame_id"] == "hammer"
        p, q = pose["pose"]["position"], pose["pose"]["orientation"]
        np.testing.assert_allclose([p["x"], p["y"], p["z"]], g.center, atol=1e-15)
        xyzw = np.array([q["x"], q["y"], q["z"], q["w"]])
        assert abs(np.linalg.norm(xyzw) - 1) < 1e-12 and q["w"] >= 0
        R = Rotation.from_quat(xyzw).as_matrix()  # scipy's quaternions are x y z w, as ROS
        np.testing.assert_allclose(R, grasp_frame(g)[:3, :3], atol=1e-12)
        np.testing.assert_allclose(R[:, 2], g.approach.direction, atol=1e-12)  # z: the approach direction
        assert abs(R[:, 1] @ g.approach.direction) < 1e-12 and np.linalg.det(R) == pytest.approx(1.0)
        ap = h["pre_grasp_approach"]
        assert ap["direction"]["header"]["frame_id"] == "hammer"
        np.testing.assert_allclose([ap["direction"]["vector"][k] for k in "xyz"], g.approach.direction, atol=1e-15)
        assert (ap["desired_distance"], ap["min_distance"]) == (0.10, 0.05)
        np.testing.assert_allclose(h["approach_origin"], g.approach.origin, atol=1e-15)
        if g.gobb is None:
            assert h["box"] is None
        else:
            np.testing.assert_array_equal(h["box"]["center"], g.gobb.center)
            np.testing.assert_array_equal(h["box"]["axes"], g.gobb.axes)
            np.testing.assert_array_equal(h["box"]["extents"], g.gobb.extents)
        assert [c["finger"] for c in h["contacts"]] == [f for f in g.fingers
                                                       if np.isfinite(g.contacts[FINGERS.index(f)]).all()]
        for c in h["contacts"]:
            np.testing.assert_array_equal(c["position"], g.contacts[FINGERS.index(c["finger"])])
    op = d["object_pose"]["pose"]
    np.testing.assert_allclose([op["position"][k] for k in "xyz"], model.final_world_T_object[:3, 3], atol=1e-15)


def test_the_glb_opens_with_trimesh_and_holds_one_box_per_gobb(model, tmp_path):
    path = export_model(model, tmp_path / "scene.glb")
    loaded = trimesh.load(path)
    gobbs = {f"gobb_{g.id}": g.gobb for g in model.grasps if g.gobb is not None}
    assert gobbs and sorted(k for k in loaded.geometry if k.startswith("gobb_")) == sorted(gobbs)
    world = {name: loaded.geometry[geom].copy().apply_transform(loaded.graph[name][0])
             for name, geom in ((n, loaded.graph[n][1]) for n in loaded.graph.nodes_geometry)}
    for name, gobb in gobbs.items():
        v = world[name].vertices
        assert len(v) == 8 and gobb.contains(v, tol=1e-6).all()
        local = (v - gobb.center) @ np.asarray(gobb.axes).T
        np.testing.assert_allclose(local.max(axis=0) - local.min(axis=0), gobb.extents, atol=1e-6)
    n_contacts = len(model.contact_cloud()[0])
    assert sum(k.startswith("contact_") for k in loaded.geometry) == n_contacts
    assert sum(k.startswith("approach_") for k in loaded.geometry) == sum(g.approach is not None for g in model.grasps)
    assert len(scene(model).geometry) == len(loaded.geometry)


def test_the_ply_is_one_mesh(model, tmp_path):
    mesh = trimesh.load(export_model(model, tmp_path / "scene.ply"))
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0
    assert len(mesh.faces) == sum(len(m.faces) for m in scene(model).geometry.values())


def test_bad_params_and_formats():
    with pytest.raises(DualgraspError, match="min_distance_m"):
        ExportParams(min_distance_m=0.2)
    with pytest.raises(DualgraspError, match="frame_id"):
        ExportParams(frame_id=" ")
    from dualgrasp_fg.export import format_of

    assert format_of("a.yml") == "grasps-yaml" and format_of("a.GLB") == "glb" and format_of("a.x", "ply") == "ply"
    with pytest.raises(DualgraspError, match="names no export format"):
        format_of("a.obj")


def test_export_command(model_file, tmp_path, capsys):
    out = tmp_path / "grasps.yaml"
    assert main(["export", str(model_file), "--format", "grasps-yaml", "--out", str(out)]) == 0
    assert "grasps-yaml" in capsys.readouterr().out
    first = out.read_bytes()
    out.write_text("keep me")
    rc = main(["export", str(model_file), "--format", "grasps-yaml", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "already exists" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert out.read_text() == "keep me"
    assert main(["export", str(model_file), "--format", "grasps-yaml", "--out", str(out), "--force", "-q"]) == 0
    assert out.read_bytes() == first
    # the model itself as --out: a .json is no export's extension (bad usage, exit 2), and the model is kept
    with pytest.raises(SystemExit) as e:
        main(["export", str(model_file), "--out", str(model_file), "--format", "glb", "--force"])
    assert e.value.code == 2 and "must end in .glb" in capsys.readouterr().err
    assert load_model(model_file).method == "svd"
    assert main(["export", str(model_file), "--out", str(tmp_path / "s.glb"), "-q"]) == 0  # format from .glb
    with pytest.raises(SystemExit) as e:
        main(["export", str(model_file), "--out", str(tmp_path / "s.obj")])
    assert e.value.code == 2 and "s.obj" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["export", str(model_file), "--format", "stl", "--out", str(tmp_path / "s.stl")])
    assert e.value.code == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left


def test_export_notebook():
    from .test_notebooks import _run

    text, images = _run("06_export.ipynb")
    assert "one box per GOBB: True" in text and "grasp_pose" in text
    assert images >= 1


def test_a_model_without_features_lists_every_grasp_as_skipped(model):
    import dataclasses

    bare = dataclasses.replace(model, grasps=tuple(dataclasses.replace(g, approach=None, center=None, gobb=None)
                                                   for g in model.grasps))
    d = grasps_yaml(bare)
    assert d["grasps"] == [] and len(d["skipped"]) == len(model.grasps)
    assert all("feature extraction" in s["why"] for s in d["skipped"])
