"""An experiment spec: takes, fixed settings, a grid, trials; checked field by field.

The format (``experiments/*.toml`` are examples; top-level keys come before
the tables, as TOML requires)::

    title = "..."              # optional
    trials = 31                # runs of every cell, trial t with seed `seed + t`
    seed = 0                   # also the k-means seed of the motion models
    measure = "accuracy"       # the headline: accuracy | under_threshold | rms_keypoint
    threshold = 2.5            # world units, for under_threshold (seed 5.1)
    seed_table = "4.2"         # optional: the seed's published numbers beside ours
    seed_figures = ["4.9"]     # optional: what the seed's text says of these figures, beside ours
    train = "train"            # the take the motion models and the classifier learn from
    test = ["test"]            # the takes tracked (several: the `take` axis)

    [synth]                    # defaults of every synthesised take (SynthSettings fields)
    image_size = 128

    [takes.train]              # a take: `path = "DIR"` (relative to the spec) or SynthSettings
    transitions = 60           # fields, and `hand = "FILE"`: the hand it is drawn with
    seed = 101

    [fixed]                    # settings of every cell (TrackSettings and k)
    model = "motion"

    [grid]                     # the axes: every combination is a cell (over [fixed])
    k = [1, 3]
    particles = [128, 256]

    [quick]                    # --quick: merged over the spec, except that
    trials = 3                 # [quick.grid] or [quick.grids.*], when given,
    [quick.grid]               # replaces [grid] and [grids.*]
    k = [3]

Instead of ``[grid]``, a spec may give several named grids, ``[grids.NAME]``
(each with an optional ``title``), as a seed figure that is two plots of one
tracker: the cells are those of every grid, a cell that two grids share is run
once, and the summary has a table and box plots per grid.  A cell shows every
axis of every grid; an axis its own grid does not vary shows the cell's
setting.

Settings (in ``[fixed]`` or as grid axes): model (on the grid also a tracker:
``{model = "constrained", repeat = 20, sigma = 0.1}``, the model with settings
of its own, as the seed compares trackers tuned apart), k, particles, repeat, sigma,
gamma (a number, or "X/C": X over the cell's camera count, eq. 4.13), cameras
("all", a list of indices or names, and on the grid "subsets:N": every subset
of N cameras), stride, hand ("calibrated": the take's own, "default":
Buchholz's proportions at the default size, "proportions": Buchholz's
proportions at the calibrated hand's size, "scaled+10" / "scaled-10": the
calibrated hand 10 % larger or smaller, "horizontal": the calibrated hand
with every joint axis horizontal in its digit's frame, flexion along x and
abduction along z, "nofold": the calibrated hand without the palm-fold joint,
which the tracker then holds at 0, or a hand.toml), metric, refine (rounds of
the local search about each estimate, coordinator/filter/refine.py; 0, the
default here: the seed's filter alone, as its tables ran); in
``[fixed]`` only: init, max_frames, resampling, wrist_cut, motion_model (a
file; else trained from the `train` take per k), classifier (likewise).
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.atomic import read_toml
from common.errors import FormatError

AXES = ("model", "k", "particles", "repeat", "sigma", "gamma", "cameras", "stride", "hand", "metric", "refine",
        "take")
FIXED_ONLY = ("init", "max_frames", "resampling", "wrist_cut", "motion_model", "classifier")
MEASURES = ("accuracy", "under_threshold", "rms_keypoint")
SEED_TABLES = ("4.2", "4.3")
TOP_KEYS = ("title", "trials", "seed", "measure", "threshold", "seed_table", "seed_figures", "train", "test", "synth", "takes",
            "fixed", "grid", "grids", "quick")
SYNTH_FIELDS = ("variant", "num_cameras", "image_size", "transitions", "frames_per_transition", "frames", "seed",
                "faults", "first_frame", "fps", "label_every", "keypoints_every", "keypoint_noise", "kind")
HAND_WORDS = ("calibrated", "default", "proportions", "horizontal", "nofold")
HAND_SCALED = re.compile(r"^scaled([+-]\d+(?:\.\d+)?)$")
GAMMA_PER_CAMERA = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*/\s*C\s*$")
SUBSETS = re.compile(r"^subsets:(\d+)$")

# what a cell starts from before [fixed] and the grid: the seed's protocol at the
# gamma that tracks at phalanx's image sizes (README, "gamma and the image size")
DEFAULTS: dict[str, Any] = {"model": "motion", "k": 3, "particles": 256, "repeat": 5, "sigma": None,
                            "gamma": 6.0, "cameras": "all", "stride": 1, "hand": "calibrated",
                            "metric": "chamfer", "init": "keypoints", "max_frames": None,
                            "resampling": "multinomial", "wrist_cut": None, "motion_model": None,
                            "classifier": None, "refine": 0}
# settings that came after the first results were written: at these values a cell's
# hash leaves them out, so that the cells of earlier runs keep their names (and resume)
LATER: dict[str, Any] = {"refine": 0}


def merge_quick(data: dict) -> dict:
    """The spec with its ``[quick]`` table merged over it (``[quick.grid]`` or ``[quick.grids]``
    replaces both ``[grid]`` and ``[grids]``)."""
    quick = data.get("quick") or {}
    out = copy.deepcopy({k: v for k, v in data.items() if k != "quick"})

    def merge(into: dict, over: dict) -> None:
        for k, v in over.items():
            if isinstance(v, dict) and isinstance(into.get(k), dict):
                merge(into[k], v)
            else:
                into[k] = copy.deepcopy(v)

    if "grid" in quick or "grids" in quick:
        out.pop("grid", None)
        out.pop("grids", None)
    for k, v in quick.items():
        if k in ("grid", "grids"):
            out[k] = copy.deepcopy(v)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclass
class Take:
    name: str
    path: Path | None = None  # an existing sequence
    synth: dict | None = None  # SynthSettings fields
    hand: Path | None = None  # the hand a synthesised take is drawn with
    cameras: list[str] = field(default_factory=list)


@dataclass
class Cell:
    id: str
    axes: dict  # the grid's values, as the spec gives them
    settings: dict  # every setting, resolved: cameras as indices, gamma as a number
    take: str
    grids: list[str] = field(default_factory=list)  # the named grids it belongs to

    def label(self) -> str:
        return ", ".join(f"{k}={format_value(v)}" for k, v in self.axes.items()) or "all"


@dataclass
class Grid:
    name: str | None  # None: the spec's one [grid]
    title: str | None
    axes: list[tuple[str, list]]


@dataclass
class Spec:
    path: Path
    quick: bool
    title: str
    trials: int
    seed: int
    measure: str
    threshold: float
    seed_table: str | None
    train: str | None
    tests: list[str]
    takes: dict[str, Take]
    fixed: dict
    grids: list[Grid]
    raw: dict
    seed_figures: list[str] = field(default_factory=list)

    @property
    def axes(self) -> list[str]:
        """Every grid's axes, in the order they first appear."""
        out: list[str] = []
        for g in self.grids:
            out += [a for a, _ in g.axes if a not in out]
        return out

    @property
    def named(self) -> bool:
        return self.grids[0].name is not None

    def cells(self) -> list[Cell]:
        return expand(self)

    def trial_list(self) -> list[tuple[Cell, int]]:
        """Every (cell, trial index), cell by cell, in the grid's order."""
        return [(c, t) for c in self.cells() for t in range(self.trials)]

    def to_dict(self) -> dict:
        return {"spec": str(self.path), "quick": self.quick, "title": self.title, "trials": self.trials,
                "seed": self.seed, "measure": self.measure, "threshold": self.threshold,
                "seed_table": self.seed_table, "train": self.train, "test": self.tests,
                "axes": self.axes,
                **({"seed_figures": self.seed_figures} if self.seed_figures else {}),
                **({"grids": [{"name": g.name, "title": g.title, "axes": [a for a, _ in g.axes]}
                              for g in self.grids]} if self.named else {})}


def format_value(v) -> str:
    if isinstance(v, dict):
        rest = ",".join(f"{k}={format_value(x)}" for k, x in v.items() if k != "model")
        return f"{v.get('model')}({rest})" if rest else str(v.get("model"))
    if isinstance(v, list):
        return "{" + ",".join(map(str, v)) + "}"
    return str(v)


def _error(path: Path, field_name: str, message: str) -> FormatError:
    return FormatError(path, field_name, message)


def _int(path, name, v, low=1) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise _error(path, name, f"expected an integer >= {low}, got {v!r}")
    return v


def _number(path, name, v, positive=True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise _error(path, name, f"expected a {'positive ' if positive else ''}number, got {v!r}")
    return float(v)


def check_value(path: Path, name: str, axis: str, v, takes: dict[str, Take], tests: list[str], grid: bool):
    """One setting's value, checked; ``name`` is the field for the message."""
    from common.render import METRICS

    from coordinator.track import MODELS

    if axis == "model" and isinstance(v, dict) and grid:
        # a tracker: the model with settings of its own, e.g. {model = "constrained", repeat = 20, sigma = 0.1}
        if "model" not in v:
            raise _error(path, name, "a table of the model axis needs model = NAME")
        for k, x in v.items():
            if k not in AXES or k in ("take", "cameras"):
                raise _error(path, f"{name}.{k}", "not a setting a tracker of the model axis can carry")
            check_value(path, f"{name}.{k}", k, x, takes, tests, grid=False)
    elif axis == "model":
        if v not in MODELS:
            raise _error(path, name, f"expected one of {', '.join(MODELS)}, got {v!r}")
    elif axis in ("k", "particles", "repeat", "stride"):
        _int(path, name, v)
    elif axis == "refine":
        _int(path, name, v, low=0)
    elif axis == "max_frames":
        if v is not None:
            _int(path, name, v)
    elif axis == "sigma":
        if v is not None:
            _number(path, name, v)
    elif axis == "wrist_cut":
        if v is not None:
            _number(path, name, v, positive=False)
    elif axis == "gamma":
        if isinstance(v, str):
            if not GAMMA_PER_CAMERA.match(v) or float(GAMMA_PER_CAMERA.match(v).group(1)) <= 0:
                raise _error(path, name, f"expected a positive number or \"X/C\" (X over the camera count), got {v!r}")
        else:
            _number(path, name, v)
    elif axis == "metric":
        if v not in METRICS:
            raise _error(path, name, f"expected one of {', '.join(METRICS)}, got {v!r}")
    elif axis == "hand":
        if not isinstance(v, str) or not (v in HAND_WORDS or HAND_SCALED.match(v) or v.endswith(".toml")):
            raise _error(path, name, f"expected calibrated, default, proportions, horizontal, nofold, scaled+X, "
                                     f"scaled-X (percent) or a hand .toml file, got {v!r}")
        m = HAND_SCALED.match(v)
        if m and not -100 < float(m.group(1)) < 1000:
            raise _error(path, name, f"expected a scale above -100 %, got {v!r}")
        if v.endswith(".toml") and not (path.parent / v).is_file():
            raise _error(path, name, f"hand file {path.parent / v} not found")
    elif axis == "cameras":
        if v == "all":
            return
        m = SUBSETS.match(v) if isinstance(v, str) else None
        if m:
            if not grid:
                raise _error(path, name, "\"subsets:N\" expands to several cells: give it on the grid")
            n = int(m.group(1))
            for t in tests:
                if not 1 <= n <= len(takes[t].cameras):
                    raise _error(path, name, f"take {t!r} has {len(takes[t].cameras)} cameras, no subsets of {n}")
            return
        if not isinstance(v, list) or not v:
            raise _error(path, name, f"expected \"all\", \"subsets:N\" or a list of camera indices or names, "
                                     f"got {v!r}")
        for t in tests:
            names = takes[t].cameras
            for c in v:
                ok = (isinstance(c, int) and not isinstance(c, bool) and 0 <= c < len(names)) or c in names
                if not ok:
                    raise _error(path, name, f"camera {c!r} is not one of take {t!r}'s {len(names)} cameras "
                                             f"({', '.join(names)})")
    elif axis == "take":
        if v not in tests:
            raise _error(path, name, f"expected one of the test takes {tests}, got {v!r}")
    elif axis == "init":
        if not isinstance(v, str):
            raise _error(path, name, f"expected auto, truth, keypoints or a pose file, got {v!r}")
    elif axis == "resampling":
        if not isinstance(v, str):
            raise _error(path, name, f"expected a resampling scheme's name, got {v!r}")
    elif axis in ("motion_model", "classifier"):
        if v is not None and not (isinstance(v, str) and (path.parent / v).is_file()):
            raise _error(path, name, f"expected an existing file (relative to the spec), got {v!r}")


def _take(path: Path, name: str, t, synth_defaults: dict) -> Take:
    where = f"takes.{name}"
    if not isinstance(t, dict):
        raise _error(path, where, "expected a table")
    if "path" in t:
        extra = sorted(set(t) - {"path"})
        if extra:
            raise _error(path, f"{where}.{extra[0]}", "a take given by path takes no synthesis settings")
        d = path.parent / str(t["path"])
        if not (d / "sequence.toml").is_file():
            raise _error(path, f"{where}.path", f"{d} is not a sequence (no sequence.toml)")
        from common.sequence import Sequence

        with Sequence.open(d) as s:
            cams = list(s.info.cameras)
        return Take(name, path=d.resolve(), cameras=cams)
    fields = {**synth_defaults, **{k: v for k, v in t.items() if k != "hand"}}
    for k in fields:
        if k not in SYNTH_FIELDS:
            raise _error(path, f"{where}.{k}", f"unknown synthesis setting; expected one of {', '.join(SYNTH_FIELDS)} "
                                               "(or path = \"DIR\" for a recorded take)")
    hand = None
    if "hand" in t:
        hand = path.parent / str(t["hand"])
        if not hand.is_file():
            raise _error(path, f"{where}.hand", f"hand file {hand} not found")
    from coordinator.synthesis.synth import SynthSettings

    try:
        s = SynthSettings(name=name, **fields)
    except (TypeError, ValueError) as e:
        raise _error(path, where, str(e)) from None
    from common.rig import default_rig

    cams = [c.name for c in default_rig(s.num_cameras, (s.image_size, s.image_size))]
    return Take(name, synth=fields, hand=hand, cameras=cams)


def load_spec(path: str | Path, quick: bool = False) -> Spec:
    """Read and check a spec; every problem is a FormatError naming the file and the field."""
    path = Path(path)
    raw = read_toml(path)
    for k in raw:
        if k not in TOP_KEYS:
            raise _error(path, k, f"unknown field; expected one of {', '.join(TOP_KEYS)}")
    if quick and not isinstance(raw.get("quick"), dict):
        raise _error(path, "quick", "--quick needs a [quick] table in the spec")
    data = merge_quick(raw) if quick else {k: v for k, v in raw.items() if k != "quick"}
    title = str(data.get("title", path.stem))
    trials = _int(path, "trials", data.get("trials", 31))
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise _error(path, "seed", f"expected a non-negative integer, got {seed!r}")
    measure = data.get("measure", "accuracy")
    if measure not in MEASURES:
        raise _error(path, "measure", f"expected one of {', '.join(MEASURES)}, got {measure!r}")
    threshold = _number(path, "threshold", data.get("threshold", 2.5))
    seed_table = data.get("seed_table")
    if seed_table is not None:
        seed_table = str(seed_table)
        if seed_table not in SEED_TABLES:
            raise _error(path, "seed_table", f"expected one of {', '.join(SEED_TABLES)}, got {data['seed_table']!r}")
    seed_figures = data.get("seed_figures", [])
    if isinstance(seed_figures, str):
        seed_figures = [seed_figures]
    from coordinator.experiment.summary import seed_figure_names

    known = seed_figure_names()
    if not isinstance(seed_figures, list) or any(not isinstance(f, str) or f not in known for f in seed_figures):
        raise _error(path, "seed_figures", f"expected figures of {', '.join(known)}, got {data['seed_figures']!r}")
    synth_defaults = data.get("synth", {})
    if not isinstance(synth_defaults, dict):
        raise _error(path, "synth", "expected a table of synthesis settings")
    takes_raw = data.get("takes")
    if not isinstance(takes_raw, dict) or not takes_raw:
        raise _error(path, "takes", "expected at least one [takes.NAME] table")
    takes = {name: _take(path, name, t, synth_defaults) for name, t in takes_raw.items()}
    train = data.get("train")
    if train is not None and train not in takes:
        raise _error(path, "train", f"expected one of the takes {sorted(takes)}, got {train!r}")
    tests = data.get("test")
    if isinstance(tests, str):
        tests = [tests]
    if not isinstance(tests, list) or not tests or any(t not in takes for t in tests):
        raise _error(path, "test", f"expected a take or a list of takes of {sorted(takes)}, got {data.get('test')!r}")
    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict):
        raise _error(path, "fixed", "expected a table of settings")
    for k, v in fixed.items():
        if k not in AXES and k not in FIXED_ONLY or k == "take":
            raise _error(path, f"fixed.{k}", f"unknown setting; expected one of {', '.join(a for a in AXES if a != 'take')}, "
                                             f"{', '.join(FIXED_ONLY)}")
        check_value(path, f"fixed.{k}", k, v, takes, tests, grid=False)
    if "grid" in data and "grids" in data:
        raise _error(path, "grids", "give one [grid] or named [grids.NAME] tables, not both")
    if "grids" in data:
        named = data["grids"]
        if not isinstance(named, dict) or not named or not all(isinstance(g, dict) for g in named.values()):
            raise _error(path, "grids", "expected one or more [grids.NAME] tables of axes")
        grids = []
        for name, g in named.items():
            g_title = g.get("title")
            if g_title is not None and not isinstance(g_title, str):
                raise _error(path, f"grids.{name}.title", f"expected a string, got {g_title!r}")
            axes = _grid_axes(path, f"grids.{name}", {k: v for k, v in g.items() if k != "title"}, takes, tests)
            grids.append(Grid(str(name), g_title, axes))
    else:
        grids = [Grid(None, None, _grid_axes(path, "grid", data.get("grid", {}), takes, tests))]
    models = [fixed.get("model", DEFAULTS["model"])] + [v for g in grids for v in dict(g.axes).get("model", [])]
    motion_needed = any((v.get("model") if isinstance(v, dict) else v) == "motion" for v in models)
    if motion_needed and train is None and not fixed.get("motion_model"):
        raise _error(path, "train", "model \"motion\" needs a train take (or fixed.motion_model)")
    spec = Spec(path, quick, title, trials, seed, measure, threshold, seed_table, train, tests, takes, fixed, grids,
                raw, seed_figures)
    spec.cells()  # every cell resolves, or the message says which field does not
    return spec


def _grid_axes(path: Path, where: str, grid_raw, takes: dict[str, Take], tests: list[str]) -> list[tuple[str, list]]:
    """One grid's axes, checked; ``where`` is its field ("grid" or "grids.NAME")."""
    if not isinstance(grid_raw, dict):
        raise _error(path, where, "expected a table of axes")
    grid = []
    for k, vs in grid_raw.items():
        if k not in AXES:
            raise _error(path, f"{where}.{k}", f"unknown axis; expected one of {', '.join(AXES)}")
        if not isinstance(vs, list) or not vs:
            raise _error(path, f"{where}.{k}", f"expected a non-empty list of values, got {vs!r}")
        for i, v in enumerate(vs):
            if v in vs[:i]:
                raise _error(path, f"{where}.{k}[{i}]", f"{v!r} is given twice")
        for i, v in enumerate(vs):
            check_value(path, f"{where}.{k}[{i}]", k, v, takes, tests, grid=True)
        grid.append((k, vs))
    if len(tests) > 1 and "take" not in grid_raw:
        grid.insert(0, ("take", list(tests)))
    return grid


def cell_id(axes: dict, settings: dict) -> str:
    """A readable, stable name: the axes' values and a hash of every setting."""
    slug = "-".join(f"{k}{format_value(v)}" for k, v in axes.items()) or "cell"
    slug = re.sub(r"[^A-Za-z0-9.+=_-]+", "_", slug.replace("{", "").replace("}", "").replace(",", "_"))[:80]
    hashed = {k: v for k, v in settings.items() if not (k in LATER and v == LATER[k])}
    digest = hashlib.sha256(json.dumps(hashed, sort_keys=True).encode()).hexdigest()[:8]
    return f"{slug}-{digest}"


def _camera_sets(value, names: list[str]) -> list[list[int]]:
    if value == "all":
        return [list(range(len(names)))]
    m = SUBSETS.match(value) if isinstance(value, str) else None
    if m:
        return [list(c) for c in itertools.combinations(range(len(names)), int(m.group(1)))]
    return [sorted({c if isinstance(c, int) else names.index(c) for c in value})]


def _setting_shown(axis: str, s: dict, base: dict):
    """What a cell shows for an axis its own grid does not vary: its setting (cameras and gamma as given)."""
    if axis in ("cameras", "gamma"):
        return base[axis]
    return s["take"] if axis == "take" else s[axis]


def expand(spec: Spec) -> list[Cell]:
    """The grids' cells in order (grid by grid, the first axis slowest); "subsets:N" gives one cell
    a subset; a cell of named grids that an earlier grid has is that cell, joining the later grid."""
    union = spec.axes
    cells: list[Cell] = []
    by_settings: dict[str, Cell] = {}
    for g in spec.grids:
        for c in _expand_grid(spec, g):
            if g.name is not None:
                c.axes = {a: c.axes[a] if a in c.axes else _setting_shown(a, c.settings, {**DEFAULTS, **spec.fixed})
                          for a in union}
                c.id = cell_id(c.axes, c.settings)
                key = json.dumps(c.settings, sort_keys=True)
                if key in by_settings:
                    by_settings[key].grids.append(g.name)
                    continue
                c.grids = [g.name]
                by_settings[key] = c
            cells.append(c)
    return cells


def _expand_grid(spec: Spec, grid: Grid) -> list[Cell]:
    base = {**DEFAULTS, **spec.fixed}
    cells: list[Cell] = []
    axes = [a for a, _ in grid.axes]
    for combo in itertools.product(*[vs for _, vs in grid.axes]):
        values = dict(zip(axes, combo))
        take = values.get("take", spec.tests[0])
        names = spec.takes[take].cameras
        cam_value = values.get("cameras", base["cameras"])
        for cams in _camera_sets(cam_value, names):
            shown = dict(values)
            if "cameras" in shown:
                shown["cameras"] = "all" if cam_value == "all" else cams
            s = {**base, **{k: v for k, v in values.items() if k != "take"}}
            if isinstance(s["model"], dict):
                s.update(s["model"])
            s["cameras"] = cams
            g = s["gamma"]
            s["gamma_rule"] = "per_camera" if isinstance(g, str) else "fixed"
            s["gamma"] = (float(GAMMA_PER_CAMERA.match(g).group(1)) / len(cams)) if isinstance(g, str) else float(g)
            s["take"] = take
            s["threshold"] = spec.threshold
            cells.append(Cell(cell_id(shown, s), shown, s, take))
    ids = [c.id for c in cells]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise _error(spec.path, "grid" if grid.name is None else f"grids.{grid.name}",
                     f"two cells have the same settings ({dup}): a value given twice?")
    return cells
