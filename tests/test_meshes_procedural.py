"""The embedded procedural set: real categories, normalised, asymmetric, deterministic."""
import subprocess

import numpy as np
import pyarrow.parquet as pq
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.meshsets import procedural
from tests.dvc_stages import stage_argv
from pipeline.meshsets.sources import build_index
from pipeline.meshsets.loading import load_normalized_mesh
from pipeline.params import MeshesConfig


def test_at_least_twelve_categories_with_varied_objects():
    assert len(procedural.CATEGORIES) >= 12
    for category in procedural.CATEGORIES:
        extents = np.array([procedural.make_object(category, 0, f"{category}_{i:04d}").extents for i in range(4)])
        # objects of one category differ in proportion (the parametric family is not a constant)
        assert np.ptp(extents / extents.max(axis=1, keepdims=True), axis=0).max() > 0.02, category


def test_objects_are_normalised_and_coloured():
    for category in procedural.CATEGORIES:
        mesh = procedural.make_object(category, 3, f"{category}_0001")
        lo, hi = mesh.bounds
        assert np.allclose((lo + hi) / 2, 0, atol=1e-9), category
        assert np.isclose(np.max(hi - lo), 1.0), category
        colours = mesh.visual.vertex_colors[:, :3]
        assert len(np.unique(colours // 32, axis=0)) >= 4, f"{category}: too few distinct colours"


def _coloured_cloud(mesh, seed, n=5000):
    points, _, colours = trimesh.sample.sample_surface(mesh, n, sample_color=True, seed=seed)
    return np.concatenate([points, colours[:, :3] / 255.0 * 0.5], axis=1)  # (n, 6)


def symmetry_ratio(mesh) -> float:
    """Smallest mismatch under 90/180 deg turns about the principal axes, over the sampling floor.

    About 1 for a surface that maps onto itself; clearly above 1 when no such turn exists.
    """
    reference, probe = _coloured_cloud(mesh, 1), _coloured_cloud(mesh, 2)
    tree = cKDTree(reference)
    floor = tree.query(probe)[0].mean()
    centre = reference[:, :3].mean(axis=0)
    _, _, axes = np.linalg.svd(reference[:, :3] - centre, full_matrices=False)
    worst = np.inf
    for axis in axes:
        for degrees in (90, 180):
            turn = trimesh.transformations.rotation_matrix(np.radians(degrees), axis)[:3, :3]
            moved = probe.copy()
            moved[:, :3] = (probe[:, :3] - centre) @ turn.T + centre
            worst = min(worst, tree.query(moved)[0].mean() / floor)
    return worst


def test_symmetry_check_detects_a_symmetric_object():
    plain_box = trimesh.creation.box(extents=[1.0, 0.6, 0.3])
    plain_box.visual.vertex_colors = [200, 50, 50, 255]
    assert symmetry_ratio(plain_box) < 1.5


@pytest.mark.parametrize("category", sorted(procedural.CATEGORIES))
def test_no_rotational_symmetry_in_shape_and_appearance(category):
    for i in range(2):
        mesh = procedural.make_object(category, 0, f"{category}_{i:04d}")
        assert symmetry_ratio(mesh) > 2.0, f"{category}_{i:04d} maps onto itself under a turn"


def test_object_does_not_depend_on_other_objects():
    a = procedural.make_object("mug", 5, "mug_0007")
    b = procedural.make_object("mug", 5, "mug_0007")
    c = procedural.make_object("mug", 6, "mug_0007")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.visual.vertex_colors, b.visual.vertex_colors)
    assert not np.array_equal(a.vertices, c.vertices) or not np.array_equal(a.visual.vertex_colors, c.visual.vertex_colors)


def test_build_index_writes_glbs_that_load_back(tmp_path):
    config = MeshesConfig(objects_per_category=2, categories=("mug", "car"))
    rows = build_index(config, tmp_path / "meshes").to_pylist()
    assert [r["object_id"] for r in rows] == ["car_0000", "car_0001", "mug_0000", "mug_0001"]
    for row in rows:
        mesh = load_normalized_mesh(row["mesh_path"], row["transform"])
        assert row["status"] == "ok" and len(mesh.faces) == row["n_faces"]
        assert np.isclose(np.max(mesh.extents), 1.0)
        assert mesh.visual.kind == "vertex"


def test_unknown_procedural_category_lists_the_available_ones(tmp_path):
    from pipeline.meshsets.loading import MeshSetError
    with pytest.raises(MeshSetError, match="unknown procedural categories spaceship; available: airplane"):
        build_index(MeshesConfig(categories=("spaceship",)), tmp_path)


def _run_stage(workdir, repo_root, params_text):
    (workdir / "params.yaml").write_text(params_text)
    env_path = f"{repo_root}"
    result = subprocess.run(stage_argv("meshes"), cwd=workdir, capture_output=True, text=True,
                            env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"})
    assert result.returncode == 0, result.stderr
    return result


def test_stage_in_temporary_directory_is_deterministic(tmp_path, repo_root):
    params = ("meshes:\n  objects_per_category: 3\n  assemblies: 2\n  seed: 1\n"
              "  shape_families: {blob: 0, vessel: 0, solid: 0}\n")
    outputs = []
    for name in ("a", "b"):
        workdir = tmp_path / name
        workdir.mkdir()
        result = _run_stage(workdir, repo_root, params)
        assert "0 of 38 objects rejected" in result.stderr
        files = sorted(p.relative_to(workdir) for p in (workdir / "data" / "meshes").rglob("*") if p.is_file())
        outputs.append({f: (workdir / f).read_bytes() for f in files})
    assert outputs[0].keys() == outputs[1].keys()
    assert all(outputs[0][f] == outputs[1][f] for f in outputs[0]), "same params must give the same bytes"
    table = pq.read_table(tmp_path / "a" / "data" / "meshes" / "index.parquet")
    categories = table.column("category").to_pylist()
    assert set(categories) == set(procedural.CATEGORIES) | {"assembly"}
    assert all(categories.count(c) == 3 for c in procedural.CATEGORIES) and categories.count("assembly") == 2


def test_assemblies_are_added_on_request_and_vary(tmp_path):
    from pipeline.meshsets.sources import build_procedural
    from pipeline.params import MeshesConfig, ShapeFamilies
    rows = build_procedural(MeshesConfig(categories=("mug", "assembly"), objects_per_category=1, assemblies=3),
                            tmp_path)
    assemblies = [r for r in rows if r["category"] == "assembly"]
    assert len(assemblies) == 3 and len(rows) == 4
    meshes = [trimesh.load(r["mesh_path"], force="mesh") for r in assemblies]
    assert all(np.isclose(m.extents.max(), 1.0, atol=1e-3) for m in meshes)  # normalised like every family
    assert len({len(m.faces) for m in meshes}) == 3  # different part layouts
    # a category list without "assembly" builds none; an empty list (every category) builds them too
    assert [r["category"] for r in build_procedural(MeshesConfig(categories=("mug",), objects_per_category=1,
                                                                 assemblies=3), tmp_path / "none")] == ["mug"]
    assert sum(r["category"] == "assembly" for r in build_procedural(
        MeshesConfig(objects_per_category=1, assemblies=2, shape_families=ShapeFamilies()), tmp_path / "all")) == 2


def test_procedural_set_is_the_same_built_over_processes(tmp_path):
    """meshes.workers: the objects built over two processes are the serial build's, byte for byte,
    in the same order."""
    from pipeline.meshsets.sources import build_procedural
    from pipeline.params import MeshesConfig
    config = dict(categories=("mug", "chair", "assembly"), objects_per_category=6, assemblies=6)
    serial = build_procedural(MeshesConfig(workers=1, **config), tmp_path / "serial")
    parallel = build_procedural(MeshesConfig(workers=2, **config), tmp_path / "parallel")
    assert len(serial) == 18
    assert [r["object_id"] for r in parallel] == [r["object_id"] for r in serial]
    assert [r["sha256"] for r in parallel] == [r["sha256"] for r in serial]
    strip = lambda r: {k: v for k, v in r.items() if k != "mesh_path"}  # noqa: E731
    assert [strip(r) for r in parallel] == [strip(r) for r in serial]


def test_mirrored_assemblies_are_mirror_symmetric_in_shape():
    def vertices(mirror_p, i):
        parts = procedural.build_assembly(procedural.object_rng(0, f"assembly_{i:04d}"), mirror_p=mirror_p)
        v = np.concatenate([p.mesh.vertices for p in parts])
        return v - [(v[:, 0].min() + v[:, 0].max()) / 2, 0.0, 0.0]  # the union's mirror plane is its bbox centre
    for i in range(3):
        mirror = vertices(1.0, i)
        gaps, _ = cKDTree(mirror).query(mirror * [-1.0, 1.0, 1.0])  # every vertex has its mirror image
        assert gaps.max() < 1e-9, f"assembly_{i:04d}: a reflected vertex {gaps.max():.3g} from any vertex"
        plain = vertices(0.0, i)
        assert cKDTree(plain).query(plain * [-1.0, 1.0, 1.0])[0].max() > 1e-3  # the plain one is not symmetric
        assert len(mirror) == 2 * len(plain)


def test_lathe_part_is_a_surface_of_revolution_and_options_off_keep_assemblies():
    mesh = procedural.lathe(np.random.default_rng(0), 0.3, 0.5)
    turn = trimesh.transformations.rotation_matrix(2 * np.pi / procedural.SECTIONS, [0, 0, 1])[:3, :3]
    gaps, _ = cKDTree(mesh.vertices).query(mesh.vertices @ turn.T)
    assert gaps.max() < 1e-9 and mesh.is_watertight
    radii = np.linalg.norm(mesh.vertices[:, :2], axis=1)
    assert np.ptp(radii[radii > 1e-9]) > 0.01  # the profile is not a plain cylinder
    with_lathes = procedural.make_object("assembly", 0, "assembly_0002", assembly_lathe_p=1.0)
    default = procedural.make_object("assembly", 0, "assembly_0002")
    assert not np.array_equal(with_lathes.vertices.shape, default.vertices.shape) or \
        not np.allclose(with_lathes.vertices, default.vertices)
    # both options at 0 draw nothing extra: the assemblies of the default set stay byte for byte
    again = procedural.make_object("assembly", 0, "assembly_0002", assembly_mirror_p=0.0, assembly_lathe_p=0.0)
    assert np.array_equal(again.vertices, default.vertices)
    assert np.array_equal(again.visual.vertex_colors, default.visual.vertex_colors)


def test_appearance_modes_keep_the_shape_and_colour_it_as_named():
    reference = procedural.make_object("mug", 0, "mug_0004")
    for mode in procedural.APPEARANCES:
        mesh = procedural.make_object("mug", 0, "mug_0004", appearance={mode: 1.0})
        np.testing.assert_array_equal(mesh.vertices, reference.vertices)  # one shape under every appearance
        colours = np.unique(mesh.visual.vertex_colors, axis=0)
        if mode == "plain":
            assert len(colours) == 1
        elif mode == "two_tone":
            assert 1 <= len(colours) <= 2
        else:
            assert len(colours) > 10  # gradients, stripes or noise
    # the parts mode alone (the default) is the original colouring, byte for byte
    parts = procedural.make_object("mug", 0, "mug_0004", appearance={"parts": 1.0})
    np.testing.assert_array_equal(parts.visual.vertex_colors, reference.visual.vertex_colors)
    # a mix draws each object's mode from its own generator: both modes occur over a set
    modes = set()
    for i in range(30):
        mesh = procedural.make_object("blob", 0, f"blob_{i:04d}", appearance={"plain": 1.0, "textured": 1.0})
        modes.add(len(np.unique(mesh.visual.vertex_colors, axis=0)) == 1)
    assert modes == {True, False}


@pytest.mark.parametrize("family", ["blob", "vessel", "solid"])
def test_shape_families_are_normalised_closed_enough_and_vary(family):
    meshes = [procedural.make_object(family, 0, f"{family}_{i:04d}") for i in range(4)]
    for mesh in meshes:
        assert np.max(mesh.extents) == pytest.approx(1.0) and np.allclose(mesh.bounds.mean(axis=0), 0, atol=1e-9)
        assert len(mesh.faces) < 20_000
    extents = np.array([m.extents for m in meshes])
    assert np.ptp(extents, axis=0).max() > 0.05  # the family's parameters change the proportions


def test_shape_families_are_built_on_request_and_train_only(tmp_path):
    from pipeline.meshsets.sources import build_procedural
    from pipeline.params import ShapeFamilies, SplitConfig
    from pipeline.meshsets.splits import make_split

    config = MeshesConfig(categories=("mug", "chair", "blob", "vessel"), objects_per_category=3, assemblies=0,
                          shape_families=ShapeFamilies(blob=4, vessel=2, solid=5))
    rows = build_procedural(config, tmp_path)
    assert sorted({r["category"] for r in rows}) == ["blob", "chair", "mug", "vessel"]  # solid not named: not built
    assert sum(r["category"] == "blob" for r in rows) == 4
    for seed in range(4):  # whichever category the draw holds out, never a training family
        document = make_split(rows, SplitConfig(seed=seed, test_category_count=1))
        assert document["splits"]["test"]["categories"] in (["chair"], ["mug"])


def test_appearance_categories_recolour_only_the_named_categories(tmp_path):
    from pipeline.meshsets.sources import build_procedural
    from pipeline.params import AppearanceWeights

    def colours(config, out):
        rows = build_procedural(config, out)
        return {r["object_id"]: load_normalized_mesh(r["mesh_path"]).visual.vertex_colors for r in rows}

    base = dict(categories=("mug", "assembly"), objects_per_category=2, assemblies=2, workers=1)
    plain = AppearanceWeights(parts=0.0, plain=1.0)
    before = colours(MeshesConfig(**base, appearance=AppearanceWeights()), tmp_path / "a")  # parts alone
    after = colours(MeshesConfig(**base, appearance=plain, appearance_categories=("assembly",)), tmp_path / "b")
    for object_id, original in before.items():
        if object_id.startswith("mug"):  # not named: the original colouring, byte for byte
            np.testing.assert_array_equal(after[object_id], original)
        else:  # named: one flat colour each
            assert len(np.unique(after[object_id], axis=0)) == 1 < len(np.unique(original, axis=0))


def test_object_look_names_the_look_the_built_object_has(tmp_path):
    """What evaluate breaks the validation pairs down by must be what the generator built: plain objects
    one flat colour, the others not; categories outside appearance_categories the parts colouring."""
    from pipeline.meshsets.sources import build_procedural
    from pipeline.params import AppearanceWeights

    config = MeshesConfig(categories=("mug", "assembly"), objects_per_category=2, assemblies=16, workers=1,
                          appearance=AppearanceWeights(parts=0.3, plain=0.4, textured=0.3),
                          appearance_categories=("assembly",))
    looks = set()
    for row in build_procedural(config, tmp_path):
        look = procedural.object_look(config.seed, row["object_id"], row["category"], config.appearance.as_dict(),
                                      config.appearance_categories)
        flat = len(np.unique(load_normalized_mesh(row["mesh_path"]).visual.vertex_colors, axis=0)) == 1
        assert flat == (look == "plain"), (row["object_id"], look)
        if row["category"] == "mug":
            assert look == "parts"
        looks.add(look)
    assert looks == {"parts", "plain", "textured"}
