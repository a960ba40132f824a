"""The parameter contract: ``params.yaml`` as one typed, validated, frozen object.

Each stage reads its own section (``params.render``, ``params.split`` ...). The library
sections are declared next to their code (``render.config``, ``sacpose.config``); the
pipeline's own sections are declared here. Load with :func:`load_params`.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from pipeline.config import ParamsError, from_mapping, to_mapping
from render.config import RenderConfig
from sacpose.config import LossConfig, ModelConfig
from sacpose.config import TrainConfig

__all__ = ["Params", "ParamsError", "apply_overrides", "apply_profile", "params_with_overrides", "load_params", "profile_overrides", "read_params_mapping",
           "section_digest"]


@dataclass(frozen=True)
class AppearanceWeights:
    """Relative weights of the procedural objects' appearance modes (``pipeline.meshsets.procedural.APPEARANCES``)."""

    parts: float = field(default=1.0, metadata={"min": 0.0})  # each part its own colour, gradients and stripes
    single: float = field(default=0.0, metadata={"min": 0.0})  # one colour, gradients and stripes kept
    plain: float = field(default=0.0, metadata={"min": 0.0})  # one flat material colour
    two_tone: float = field(default=0.0, metadata={"min": 0.0})  # a body and an accent material
    textured: float = field(default=0.0, metadata={"min": 0.0})  # a material under noise, a printed band half the time

    def __post_init__(self):
        if sum(self.as_dict().values()) <= 0:
            raise ValueError("appearance: every weight is 0; give at least one mode a weight above 0")

    def as_dict(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in ("parts", "single", "plain", "two_tone", "textured")}


@dataclass(frozen=True)
class ShapeFamilies:
    """How many objects of each object-like training family the procedural set adds (train only)."""

    blob: int = field(default=0, metadata={"min": 0, "max": 1_000_000})  # deformed spheres: stones, fruit, gourds
    vessel: int = field(default=0, metadata={"min": 0, "max": 1_000_000})  # surfaces of revolution, handles, spouts
    solid: int = field(default=0, metadata={"min": 0, "max": 1_000_000})  # superquadrics: rounded boxes, cushions

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in ("blob", "vessel", "solid")}


@dataclass(frozen=True)
class MeshesConfig:
    """Which mesh set to index, and how the embedded procedural set is generated."""

    # "procedural" (the embedded set), a folder ROOT/<category>/<object>, or a CSV manifest
    # with columns object_id,category,path. Relative paths resolve from the working directory.
    source: str = "procedural"
    seed: int = field(default=0, metadata={"min": 0})
    objects_per_category: int = field(default=60, metadata={"min": 1, "max": 100_000})
    # Random part assemblies (category "assembly") added to the procedural set: open-ended shape
    # diversity for training; list "assembly" in split.train_only_categories to keep them out of test.
    # Built when `categories` is empty or names "assembly".
    assemblies: int = field(default=2200, metadata={"min": 0, "max": 1_000_000})
    # Share of the assemblies made mirror-symmetric (reflected in a plane through them), and the
    # chance that a part is a random surface of revolution; 0 leaves the assemblies as they were.
    assembly_mirror_p: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    assembly_lathe_p: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    # Object-like families (train only, like the assemblies), built when `categories` is empty or names them
    # (the default: 800 beside 2200 assemblies; docs/probes.md, twenty-third stop).
    shape_families: ShapeFamilies = ShapeFamilies(blob=300, vessel=300, solid=200)
    # How the procedural objects are coloured: weights of the appearance modes, drawn per object
    # (the default: half of them in object-like looks; docs/probes.md, twenty-first stop).
    appearance: AppearanceWeights = AppearanceWeights(parts=0.5, single=0.1, plain=0.2, two_tone=0.1, textured=0.1)
    # Categories whose objects draw their appearance from `appearance`; the others keep `parts`.
    # Empty: every category. The train-only shapes alone (the default) re-colours them and leaves the
    # seen and unseen categories' objects (validation, test) exactly as they were.
    appearance_categories: tuple[str, ...] = ("assembly", "blob", "vessel", "solid")
    # Procedural categories to build (LVIS categories with `lvis_annotations`); empty means all of them.
    categories: tuple[str, ...] = ()
    # Files above this size are rejected rather than loaded (protects the render workers).
    max_file_mb: float = field(default=256.0, metadata={"min": 0.001})
    max_faces: int = field(default=2_000_000, metadata={"min": 1})
    # Processes that build the procedural set; 0 = one per core (the same files for any number).
    workers: int = field(default=0, metadata={"min": 0, "max": 256})
    # Objaverse-LVIS annotation file (category -> uids). When set, `source` is a Zero123
    # views_release root (one folder of NNN.png + NNN.npy per uid), `categories`,
    # `objects_per_category` and `seed` choose its uids, and render.backend must be views_release.
    lvis_annotations: str | None = None

    def training_families(self) -> dict[str, int]:
        """The procedural set's train-only families this section builds (assemblies and shape families with a
        count, where ``categories`` is empty or names them) -> their object counts; {} for any other source."""
        if self.source != "procedural" or self.lvis_annotations is not None:
            return {}
        counts = {"assembly": self.assemblies, **self.shape_families.as_dict()}
        return {family: count for family, count in counts.items()
                if count > 0 and (not self.categories or family in self.categories)}


@dataclass(frozen=True)
class SplitConfig:
    """Which categories are unseen (test) and which objects validate on seen categories."""

    seed: int = field(default=0, metadata={"min": 0})
    # Explicit held-out categories; when empty, `test_category_count` are drawn with the seed.
    test_categories: tuple[str, ...] = ()
    test_category_count: int = field(default=3, metadata={"min": 1})
    # Categories that only ever train (never drawn or named as unseen), e.g. the procedural "assembly".
    train_only_categories: tuple[str, ...] = ("assembly", "blob", "vessel", "solid")
    val_fraction: float = field(default=0.1, metadata={"min": 0.0, "max": 0.9})
    # At most this many training objects per seen category (not the train-only ones), drawn with the
    # seed after validation; the rest are left out of every split. 0 = all. It sets the training mix
    # apart from `meshes.objects_per_category`, which also sizes the unseen (test) categories.
    train_objects_per_category: int = field(default=1, metadata={"min": 0})


@dataclass(frozen=True)
class PackConfig:
    """How views become query/reference pairs in Arrow shards."""

    seed: int = field(default=0, metadata={"min": 0})
    max_pair_angle_deg: float = field(default=90.0, metadata={"min": 1.0, "max": 180.0})
    min_mask_px: int = field(default=25, metadata={"min": 0})
    train_pairs_per_object: int = field(default=12, metadata={"min": 1})
    eval_pairs_per_object: int = field(default=12, metadata={"min": 1})
    # Target size of one views shard; whole objects per shard. Max 1024: Arrow binary offsets are int32.
    shard_mb: float = field(default=64.0, metadata={"min": 0.01, "max": 1024.0})
    # How view crops are stored: lz4 (raw RGBA, LZ4 frame: decodes 9x faster than PNG, 1.6x its size) | png
    image_codec: Literal["lz4", "png"] = "lz4"
    # Optional folder of background images for the fixed test/val perturbation (replaces the synthetic
    # colour/gradient/noise there); training always draws synthetic backgrounds, so test images stay unseen.
    background_dir: str | None = None


LINEMOD_TEST_OBJECTS = ("cat", "benchvise", "cam", "driller", "duck")  # the paper's held-out five (BOP ids 6 2 4 8 9)
# RelPose++'s 10 unseen CO3D categories (the other 41 train)
CO3D_TEST_CATEGORIES = ("ball", "book", "couch", "frisbee", "hotdog", "kite", "remote", "sandwich", "skateboard",
                        "suitcase")


@dataclass(frozen=True)
class LinemodConfig:
    """LINEMOD (or any BOP dataset) as real photographs: the paper's pairs, scored in ``metrics/eval.json``."""

    # BOP dataset folder (the one holding <split>/, models/, e.g. .../bop/lm); null = not evaluated
    root: str | None = None
    split: str = "test"  # BOP split folder under root
    # LM names (ape ... phone) or BOP object ids as text ("6"); per-object rows, then their mean
    objects: tuple[str, ...] = LINEMOD_TEST_OBJECTS
    pairs_per_object: int = field(default=1000, metadata={"min": 1})
    # candidate pairs: relative angle below this once each camera's in-plane (first ZXZ Euler) angle is zeroed
    max_pair_angle_deg: float = field(default=90.0, metadata={"min": 1.0, "max": 180.0})
    seed: int = field(default=0, metadata={"min": 0})
    # keep: the photo's own pixels around the object (the paper's box crop) | black: outside the mask zeroed,
    # as sacpose.predict does with a mask file
    background: Literal["keep", "black"] = "keep"

    def __post_init__(self):
        if not self.objects:
            raise ValueError("objects: empty; name at least one object (e.g. cat)")


@dataclass(frozen=True)
class Co3dConfig:
    """CO3D v2 as real photographs: RelPose++'s unseen categories, random frame pairs per sequence."""

    root: str | None = None  # CO3D v2 folder holding <category>/frame_annotations.jgz; null = not evaluated
    categories: tuple[str, ...] = CO3D_TEST_CATEGORIES
    pairs_per_sequence: int = field(default=10, metadata={"min": 1})
    sequences_per_category: int = field(default=0, metadata={"min": 0, "help": "0 = every sequence"})
    seed: int = field(default=0, metadata={"min": 0})
    background: Literal["keep", "black"] = "keep"

    def __post_init__(self):
        if not self.categories:
            raise ValueError("categories: empty; name at least one CO3D category")


@dataclass(frozen=True)
class MeshSetSpec:
    """An extra mesh set scored by a trained model (``evaluate.mesh_sets``): every object is a test object."""

    name: str  # its section in metrics/eval.json
    # procedural (the generator, e.g. other appearances of the unseen categories) | pybullet_data (the
    # development set, fetched by pipeline.mesh_sets.external) | a folder ROOT/<category>/<object> | a CSV manifest
    source: str
    categories: tuple[str, ...] = ()  # procedural: the categories to build (empty: all)
    objects_per_category: int = field(default=60, metadata={"min": 1, "max": 100_000})  # procedural
    seed: int = field(default=0, metadata={"min": 0})  # procedural: meshes.seed gives the same shapes
    appearance: AppearanceWeights = AppearanceWeights()  # procedural
    # A set of few objects measures a model's difference mostly through its pairs' own noise (docs/probes.md,
    # twenty-seventh stop): more views and pairs per object narrow it. None: render.views_per_object and
    # pack.eval_pairs_per_object, as the main set.
    views_per_object: int | None = field(default=None, metadata={"min": 2, "max": 10_000})
    pairs_per_object: int | None = field(default=None, metadata={"min": 1, "max": 1_000_000})

    def __post_init__(self):
        if not re.fullmatch(r"[a-z][a-z0-9_]*", self.name) or self.name in ("test", "val", "train"):
            raise ValueError(f"name: {self.name!r} must be lower-case letters, digits and _ (not test, val or train)")


@dataclass(frozen=True)
class EvaluateConfig:
    """What the evaluate stage measures, and against what."""

    seed: int = field(default=0, metadata={"min": 0, "help": "RANSAC seed of the SIFT baseline"})
    thresholds_deg: tuple[float, ...] = field(default=(15.0, 30.0), metadata={"min": 0.0, "max": 180.0})
    angle_bin_deg: float = field(default=15.0, metadata={"min": 1.0, "max": 180.0})
    baselines: tuple[Literal["identity", "canonical", "sift"], ...] = ("identity", "canonical", "sift")
    # The validation pairs' baselines: SIFT there took 68 of evaluate's 155 s and the test's says it all.
    val_baselines: tuple[Literal["identity", "canonical", "sift"], ...] = ("identity", "canonical")
    workers: int = field(default=0, metadata={"min": 0, "max": 256,
                                              "help": "processes of the SIFT baseline; 0 = one per core"})
    # Further trained models scored on the same pairs (e.g. the `global` regression ablation),
    # each named by its file stem; missing files are skipped with a log line.
    compare_models: tuple[str, ...] = ()
    # Real photographs (README: Real images): each adds its section to metrics/eval.json when its root is set.
    linemod: LinemodConfig = LinemodConfig()
    co3d: Co3dConfig = Co3dConfig()
    # Extra mesh sets scored without retraining (stage mesh_sets renders and packs them with render: and pack:).
    mesh_sets: tuple[MeshSetSpec, ...] = (
        MeshSetSpec("dev_pybullet", "pybullet_data", views_per_object=24, pairs_per_object=48),
        MeshSetSpec("test_plain", "procedural", categories=("lamp", "mug", "teapot"),
                    appearance=AppearanceWeights(parts=0.0, plain=1.0)))

    def __post_init__(self):
        names = [spec.name for spec in self.mesh_sets]
        if len(set(names)) != len(names):
            raise ValueError(f"mesh_sets: duplicate names in {names}")


@dataclass(frozen=True)
class GateConfig:
    """The regression gate of scheduled retraining (``python -m pipeline.stages.gate``)."""

    baseline: str = field(default="reference/baseline_eval.json", metadata={"help": "committed reference metrics"})
    split: str = "test"
    method: str = "sacpose"
    max_mae_increase_deg: float = field(default=3.0, metadata={"min": 0.0})
    max_acc30_drop: float = field(default=0.05, metadata={"min": 0.0, "max": 1.0})


@dataclass(frozen=True)
class Params:
    """Every setting and seed of the pipeline, one section per stage."""

    meshes: MeshesConfig = MeshesConfig()
    render: RenderConfig = RenderConfig()
    split: SplitConfig = SplitConfig()
    pack: PackConfig = PackConfig()
    model: ModelConfig = ModelConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()
    evaluate: EvaluateConfig = EvaluateConfig()
    gate: GateConfig = GateConfig()

    def __post_init__(self):
        loose = {family: count for family, count in self.meshes.training_families().items()
                 if family not in self.split.train_only_categories and family not in self.split.test_categories}
        if loose:
            named = ", ".join(f"{family} ({count} objects)" for family, count in loose.items())
            raise ValueError(f"meshes builds the training families {named}, which split.train_only_categories does "
                             "not list: the split could draw them as unseen test categories. Add them to "
                             "split.train_only_categories (or name them in split.test_categories to test on them)")


def parse_params(data: dict[str, Any] | None, source: str = "params") -> Params:
    """Validate a parsed YAML mapping into :class:`Params`; errors name the source."""
    try:
        return from_mapping(Params, data)
    except ParamsError as err:
        raise ParamsError(f"{source}: {err}") from None


def read_params_mapping(path: Path) -> dict[str, Any]:
    """The parsed YAML mapping of a params (or profile) file; a missing or malformed file is a clear error."""
    if not path.is_file():
        raise ParamsError(f"{path}: params file not found (run from the repository root or pass --params)")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ParamsError(f"{path}: not valid YAML: {err}") from None
    if data is not None and not isinstance(data, dict):
        raise ParamsError(f"{path}: top level must be a mapping of sections, got {type(data).__name__}")
    return data or {}


def apply_profile(base: dict[str, Any], profile: dict[str, Any], source: str = "profile",
                  prefix: str = "") -> dict[str, Any]:
    """``base`` with the keys a profile changes replaced (nested mappings merge, lists replace).

    A profile only changes settings: a key that ``base`` does not have is an error, so a typo
    in a profile cannot add a setting that no stage reads.
    """
    merged = dict(base)
    for key, value in profile.items():
        dotted = f"{prefix}{key}"
        if key not in base:
            raise ParamsError(f"{source}: {dotted}: not a key of the base params file")
        if isinstance(value, dict) and isinstance(base[key], dict):
            merged[key] = apply_profile(base[key], value, source, f"{dotted}.")
        else:
            merged[key] = value
    return merged


def profile_overrides(base: dict[str, Any], profile: dict[str, Any], prefix: str = "") -> list[str]:
    """The profile as ``dvc exp run -S key=value`` overrides (values in YAML flow style)."""
    out = []
    for key, value in profile.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            out += profile_overrides(base[key], value, f"{prefix}{key}.")
        else:
            text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
            out.append(f"{prefix}{key}={text.removesuffix('...').strip()}")
    return out


def apply_overrides(base: dict[str, Any], overrides: list[str], source: str = "-S") -> dict[str, Any]:
    """``base`` with ``dvc exp run -S``-style ``key.sub=value`` overrides applied (values parsed as YAML;
    the inverse of :func:`profile_overrides`). An unknown key is an error, as in a profile."""
    profile: dict[str, Any] = {}
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ParamsError(f"{source} {item!r}: expected key.sub=value")
        node = profile
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        value = yaml.safe_load(text)
        if isinstance(value, str) and re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+", value):
            value = float(value)  # 3e-4: a float in YAML 1.2 (and to dvc exp run -S), a string to PyYAML
        node[leaf] = value
    return apply_profile(base, profile, source)


def params_with_overrides(overrides: list[str], path: str | Path = "params.yaml") -> Params:
    """A params file with ``-S key=value`` overrides, validated like the file itself (the probes' and
    benchmarks' way to vary one setting without writing a file)."""
    return parse_params(apply_overrides(read_params_mapping(Path(path)), overrides), f"{path} with -S")


def load_params(path: str | Path = "params.yaml", sections: tuple[str, ...] = (),
                profile: str | Path | None = None) -> Params:
    """Read and validate a params file. A missing or malformed file is a clear error.

    ``sections`` are the sections the caller reads: each must be in the file (a stage never
    runs on code defaults because its section was deleted). ``profile`` is an overlay
    (``profiles/*.yaml``) applied on top of the file first.
    """
    path = Path(path)
    data = read_params_mapping(path)
    source = str(path)
    if profile is not None:
        data = apply_profile(data, read_params_mapping(Path(profile)), str(profile))
        source = f"{path} + {profile}"
    params = parse_params(data, source)
    for name in sections:
        if not isinstance(data.get(name), dict):
            raise ParamsError(f"{source}: section {name}: missing (this stage reads it; see params.yaml)")
    return params


def section_digest(section: Any) -> str:
    """A stable sha256 of one config section, stored beside outputs it produced."""
    text = json.dumps(to_mapping(section), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()
