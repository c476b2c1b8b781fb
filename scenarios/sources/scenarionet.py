"""ScenarioNet / MetaDrive scenario pickles → :class:`Scenario` windows (``rectify prepare scenarionet``).

ScenarioNet converts nuScenes, Waymo, nuPlan, Argoverse 2 and Lyft into one format: a pickle of a
dict ``{id, version, length, metadata, tracks, dynamic_map_states, map_features}`` holding only
builtins and numpy arrays. Pickles can run arbitrary code, so :func:`load_pickle` uses a
restricted unpickler that admits only numpy array reconstruction (protocols 0-5), builtin
containers, ``OrderedDict`` and ``defaultdict`` (conversions of other datasets use them), each
with its arguments type-checked, and raises :class:`~rectify.errors.UnsafePickleError` for
anything else — without executing it.

Conversion (documented choices)
    * Time: ``metadata.ts`` (10 Hz) is resampled to ``--dt`` (default 0.5 s) on a grid starting at
      the first timestamp; windows of ``history_s + future_s`` start every ``--stride-s`` (1 s),
      so a ~20 s scene gives ~12 windows.
    * Targets: the file's ``metadata.tracks_to_predict`` when present (keys are track ids), else
      every moving VEHICLE (path ≥ 2 m in the window) valid over the whole window. The ego (sdc)
      is an agent but not a target unless ``--ego-as-target`` (the nuScenes prediction challenge
      does not predict the ego either).
    * Ego: ScenarioNet's nuScenes converter stores the ZOE's (w, l) as (length, width) = (1.73,
      4.08) — swapped — and the ``ego_pose`` (rear-axle) position. For nuScenes files the ego
      gets the Renault ZOE's 4.084 m × 1.730 m and is moved 1.385 m forward along its heading to
      the box centre (the same constants as the devkit adapter, see
      :mod:`rectify.scenarios.sources.nuscenes`). For other datasets a track whose length is shorter
      than its width has them swapped.
    * Kinds: VEHICLE, PEDESTRIAN, CYCLIST map directly; TRAFFIC_CONE, TRAFFIC_BARRIER and
      anything else become STATIC.
    * Lanes: ``LANE_*`` features' ``polyline`` (xy of ``[N, 2|3]``); connectivity from
      ``entry_lanes``/``exit_lanes``/``left_neighbor``/``right_neighbor`` when present, else
      successors inferred geometrically (end within 1 m of a start, heading within 60°).
    * Drivable area, first that applies: (1) the closed ``boundary_<i>`` polylines that
      ScenarioNet's nuScenes converter writes — the outline (exteriors and holes) of the union of
      nuScenes' ``drivable_area`` layer, typed as a white road line — combined by the even-odd
      rule; (2) faces bounded by ``ROAD_EDGE_*`` polylines that contain lane points (Waymo-style
      files); (3) the union of the lanes' ``polygon`` (a 1.75 m buffer of the centerline for
      lanes without one), closed over slivers narrower than 1 m.
"""

from __future__ import annotations

import argparse
import collections
import functools
import pickle
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import shapely
import shapely.geometry as sg
from rectify.errors import DatasetError, UnsafePickleError
from rectify.scenarios.schema import AgentKind, Scenario
from rectify.scenarios.sources.nuscenes import EGO_REAR_AXLE_TO_CENTER, EGO_SIZE
from rectify.scenarios.windows import (
    LaneGraph,
    Tracks,
    WindowConfig,
    add_window_arguments,
    area_from_edges,
    build_scenario,
    choose_targets,
    infer_successors,
    lanes_union,
    resample_tracks,
    split_lanes,
    target_bounds,
    window_config_from_args,
    window_starts,
)

SOURCE = "scenarionet"
DEFAULT_WINDOW = WindowConfig()
NUSCENES_EGO_SIZE = EGO_SIZE  # Renault ZOE (nuScenes ego): length, width in metres

# The only globals a pickle of numpy arrays in builtin containers needs (numpy 1.x writes
# ``numpy.core``, numpy 2 ``numpy._core``); builtins.set/frozenset appear in protocol < 4 pickles.
_NUMPY_GLOBALS = {"_reconstruct", "scalar"}
_ALLOWED = {("numpy", "ndarray"), ("numpy", "dtype"), ("builtins", "set"), ("builtins", "frozenset")}
# Types a ``collections.defaultdict`` may name as its default factory (it is only called on a
# missing key, never while loading, but anything else could run code later).
_FACTORY_TYPES = {"list": list, "dict": dict, "tuple": tuple, "int": int, "float": float, "str": str,
                  "bool": bool}


class _Factory:
    """Stands for a builtin type a pickle names only as a defaultdict's factory; never callable."""

    def __init__(self, path: Path, name: str) -> None:
        self.path, self.name, self.type = path, name, _FACTORY_TYPES[name]

    def __call__(self, *args, **kwargs):
        raise UnsafePickleError(f"{self.path}: refusing to call builtins.{self.name} while unpickling "
                                "(it may only be a defaultdict's default factory)")


class _SafeUnpickler(pickle.Unpickler):
    """Admits numpy array reconstruction, builtin containers, ``collections.OrderedDict`` and
    ``collections.defaultdict`` (with a builtin factory), ``_codecs.encode`` of text as latin-1
    (protocol 2 bytes) and numpy's ``_frombuffer`` (protocol 5 arrays) — each global wrapped so
    that its arguments are type-checked before anything is built. Everything else is refused."""

    def __init__(self, file, path: Path):
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str):
        if module == "__builtin__":  # protocol < 3 pickles written by Python 2 name builtins so
            module = "builtins"
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name in _NUMPY_GLOBALS:
            return getattr(_multiarray(), name)
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        if module == "builtins" and name in _FACTORY_TYPES:
            return _Factory(self._path, name)
        checked = _CHECKED.get((module, name))
        if checked is not None:
            return functools.partial(checked, self._path)
        raise UnsafePickleError(
            f"{self._path}: refusing to unpickle global {module}.{name} (only numpy arrays and builtin "
            "containers are allowed)")

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self._path}: refusing persistent id {pid!r} in pickle")


def _refuse(path: Path, what: str, args) -> UnsafePickleError:
    shown = ", ".join(type(a).__name__ for a in args)
    return UnsafePickleError(f"{path}: refusing {what}({shown}) in pickle (unexpected argument types)")


def _ordered_dict(path: Path, *args):
    # protocol >= 2: OrderedDict() then SETITEMS; protocol 0/1 may pass the items as one list
    if not args:
        return collections.OrderedDict()
    if len(args) == 1 and isinstance(args[0], (list, tuple)) and all(
            isinstance(p, (list, tuple)) and len(p) == 2 for p in args[0]):
        return collections.OrderedDict(args[0])
    raise _refuse(path, "collections.OrderedDict", args)


def _default_dict(path: Path, *args):
    if len(args) > 1:
        raise _refuse(path, "collections.defaultdict", args)
    factory = args[0] if args else None
    if isinstance(factory, _Factory):
        factory = factory.type
    elif factory is not None and factory not in (set, frozenset):
        raise _refuse(path, "collections.defaultdict", args)
    return collections.defaultdict(factory)


def _codecs_encode(path: Path, *args):
    # protocol 2 writes bytes (e.g. numpy's array data) as text plus ``_codecs.encode(text, "latin1")``
    if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin1", "latin-1"):
        return args[0].encode("latin1")
    raise _refuse(path, "_codecs.encode", args)


def _bytes(path: Path, *args):
    # protocol < 3 writes an empty bytes object as ``bytes()``
    if not args or (len(args) == 1 and isinstance(args[0], bytes)):
        return bytes(*args)
    raise _refuse(path, "builtins.bytes", args)


def _frombuffer(path: Path, *args):
    # protocol 5 arrays: numpy.core.numeric._frombuffer(buffer, dtype, shape, order)
    if (len(args) == 4 and isinstance(args[0], (bytes, bytearray, pickle.PickleBuffer))
            and isinstance(args[1], np.dtype) and not args[1].hasobject and isinstance(args[2], tuple)
            and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in args[2])
            and args[3] in ("C", "F")):
        buf, dtype, shape, order = args
        try:
            return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order)
        except ValueError as e:
            raise DatasetError(f"{path}: inconsistent array in pickle ({e})") from e
    raise _refuse(path, "numpy _frombuffer", args)


_CHECKED = {
    ("collections", "OrderedDict"): _ordered_dict,
    ("collections", "defaultdict"): _default_dict,
    ("_codecs", "encode"): _codecs_encode,
    ("builtins", "bytes"): _bytes,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
}


def _multiarray():
    try:
        import numpy._core.multiarray as ma  # numpy >= 2 (and the 1.26 forward-compat alias)
    except ImportError:  # pragma: no cover - older numpy
        import numpy.core.multiarray as ma
    return ma


def load_pickle(path: str | Path) -> dict:
    """Load a ScenarioNet pickle with the restricted unpickler; the top level must be a dict."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = _SafeUnpickler(f, path).load()
    except UnsafePickleError:
        raise
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: file not found") from e
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as e:
        raise DatasetError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: top level must be a dict, got {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------------- parsing
def _get(d, key: str, path: Path, where: str, types=None):
    if not isinstance(d, dict) or key not in d:
        raise DatasetError(f"{path}: missing field {where}{key}")
    v = d[key]
    if types is not None and not isinstance(v, types):
        raise DatasetError(f"{path}: field {where}{key} must be {types}, got {type(v).__name__}")
    return v


def _array(v, path: Path, where: str, shape_tail: tuple[int, ...] | None, length: int | None) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: field {where} is not numeric ({e})") from e
    if shape_tail is not None and (a.ndim != 1 + len(shape_tail) or any(
            t is not None and a.shape[1 + i] < t for i, t in enumerate(shape_tail))):
        raise DatasetError(f"{path}: field {where} has shape {list(a.shape)}, expected [T, {', '.join(map(str, shape_tail))}]")
    if length is not None and a.shape[0] != length:
        raise DatasetError(f"{path}: field {where} has {a.shape[0]} steps, expected {length}")
    return a


_KINDS = {"VEHICLE": AgentKind.VEHICLE, "PEDESTRIAN": AgentKind.PEDESTRIAN, "CYCLIST": AgentKind.CYCLIST}


def parse_tracks(data: dict, path: Path) -> tuple[Tracks, str]:
    """Tracks at the file's rate (global frame) and the sdc id. Raises DatasetError naming the field."""
    meta = _get(data, "metadata", path, "", dict)
    tracks = _get(data, "tracks", path, "", dict)
    if not tracks:
        raise DatasetError(f"{path}: field tracks is empty")
    ts = meta.get("ts")
    length = None
    if ts is not None:
        ts = _array(ts, path, "metadata.ts", (), None)
        length = len(ts)
    sdc = str(meta.get("sdc_id", ""))
    dataset = str(meta.get("dataset", ""))
    ids, xy, yaw, vel, valid, size, kind = [], [], [], [], [], [], []
    for tid, tr in tracks.items():
        w = f"tracks[{tid!r}]."
        state = _get(tr, "state", path, w, dict)
        ttype = str(_get(tr, "type", path, w))
        pos = _array(_get(state, "position", path, w + "state."), path, w + "state.position", (2,), length)
        length = length or len(pos)
        head = _array(_get(state, "heading", path, w + "state."), path, w + "state.heading", None, length).reshape(length, -1)[:, 0]
        v = _array(_get(state, "velocity", path, w + "state."), path, w + "state.velocity", (2,), length)
        ok = _array(_get(state, "valid", path, w + "state."), path, w + "state.valid", None, length).reshape(length) > 0.5
        lw = []
        for k in ("length", "width"):
            a = _array(_get(state, k, path, w + "state."), path, w + f"state.{k}", None, length).reshape(length, -1)[:, 0]
            lw.append(float(np.median(a[ok])) if ok.any() else 0.0)
        if str(tid) == sdc and dataset.lower().startswith("nuscenes"):
            lw = list(NUSCENES_EGO_SIZE)
            pos = pos.copy()
            pos[:, 0] += EGO_REAR_AXLE_TO_CENTER * np.cos(head)
            pos[:, 1] += EGO_REAR_AXLE_TO_CENTER * np.sin(head)
        elif lw[0] < lw[1]:
            lw = lw[::-1]
        ids.append(str(tid))
        xy.append(pos[:, :2])
        yaw.append(head)
        vel.append(v[:, :2])
        valid.append(ok)
        size.append(lw)
        kind.append(int(_KINDS.get(ttype.upper(), AgentKind.STATIC)))
    if ts is None:
        rate = float(meta.get("sample_rate", 0.1))
        ts = np.arange(length) * rate
    valid_a = np.asarray(valid)
    if not valid_a.any():
        raise DatasetError(f"{path}: field tracks has no valid state")
    for name, arr in (("position", np.asarray(xy)), ("heading", np.asarray(yaw)), ("velocity", np.asarray(vel))):
        bad = ~np.isfinite(arr.reshape(*valid_a.shape, -1)).all(-1) & valid_a
        if bad.any():
            a = int(np.nonzero(bad)[0][0])
            raise DatasetError(f"{path}: field tracks[{ids[a]!r}].state.{name} is NaN/inf at a valid step")
    size_a = np.asarray(size, dtype=np.float64)
    size_a = np.where(size_a > 0, size_a, 0.5)  # a present agent needs a positive box
    return Tracks(np.asarray(xy), np.asarray(yaw), np.asarray(vel), valid_a, size_a,
                  np.asarray(kind, dtype=np.int64), ids, np.asarray(ts, dtype=np.float64)), sdc


def _id_list(v) -> list[str]:
    if v is None:
        return []
    if isinstance(v, (list, tuple, np.ndarray)):
        out = []
        for x in v:
            out.append(str(x.get("feature_id", x.get("id"))) if isinstance(x, dict) else str(x))
        return out
    return [str(v)]


def parse_map(data: dict, path: Path) -> tuple[LaneGraph, list[np.ndarray], list[np.ndarray], list[np.ndarray],
                                               list[np.ndarray]]:
    """Lanes (global), lane polygons, centerlines of lanes without a polygon, road-edge polylines
    and closed drivable-area boundary rings."""
    features = _get(data, "map_features", path, "", dict)
    center, polys, bare, edges, rings = {}, [], [], [], []
    succ, neigh, speed = {}, {}, {}
    for fid, f in features.items():
        if not isinstance(f, dict):
            raise DatasetError(f"{path}: field map_features[{fid!r}] must be a dict")
        ftype = str(f.get("type", ""))
        if ftype.startswith("LANE"):
            line = _array(_get(f, "polyline", path, f"map_features[{fid!r}]."), path,
                          f"map_features[{fid!r}].polyline", (2,), None)
            center[str(fid)] = line[:, :2]
            if f.get("polygon") is not None and len(f["polygon"]) >= 3:
                polys.append(_array(f["polygon"], path, f"map_features[{fid!r}].polygon", (2,), None)[:, :2])
            elif len(line) >= 2:
                bare.append(line[:, :2])
            if "exit_lanes" in f:
                succ[str(fid)] = _id_list(f.get("exit_lanes"))
            neigh[str(fid)] = _id_list(f.get("left_neighbor")) + _id_list(f.get("right_neighbor"))
            if f.get("speed_limit_mph"):
                speed[str(fid)] = float(f["speed_limit_mph"]) * 0.44704
            elif f.get("speed_limit_kmh"):
                speed[str(fid)] = float(f["speed_limit_kmh"]) / 3.6
        elif str(fid).startswith("boundary_") and "polyline" in f:
            ring = _array(f["polyline"], path, f"map_features[{fid!r}].polyline", (2,), None)[:, :2]
            if len(ring) >= 4 and np.linalg.norm(ring[0] - ring[-1]) < 1e-3:
                rings.append(ring)
        elif ftype.startswith("ROAD_EDGE"):
            edges.append(_array(_get(f, "polyline", path, f"map_features[{fid!r}]."), path,
                                f"map_features[{fid!r}].polyline", (2,), None)[:, :2])
    graph = LaneGraph.from_ids(center, succ, neigh, None, speed)
    if not succ:  # no connectivity in the file: infer it from geometry
        graph.successors = infer_successors(graph.centerlines)
    return graph, polys, bare, edges, rings


def rings_area(rings: list[np.ndarray]):
    """Even-odd combination of closed rings: a ring inside an odd number of others is a hole."""
    area = sg.Polygon()
    for ring in rings:
        poly = sg.Polygon(ring)
        area = area.symmetric_difference(poly if poly.is_valid else shapely.make_valid(poly))
    return area


def find_files(directory: str | Path) -> list[Path]:
    """ScenarioNet scenario pickles below ``directory`` (recursive; ``dataset_*`` index files skipped)."""
    d = Path(directory)
    if not d.is_dir():
        raise DatasetError(f"{d}: not a directory")
    files = sorted(p for p in d.rglob("*.pkl") if not p.name.startswith(("dataset_summary", "dataset_mapping")))
    if not files:
        raise DatasetError(f"{d}: no ScenarioNet *.pkl scenario files found")
    return files


def scenarios_from_file(path: str | Path, cfg: WindowConfig = DEFAULT_WINDOW, *,
                        ego_as_target: bool = False) -> Iterator[Scenario]:
    """Every (window, target) scenario of one ScenarioNet file, in time then track order."""
    path = Path(path)
    data = load_pickle(path)
    raw, sdc = parse_tracks(data, path)
    meta = data["metadata"]
    t0 = raw.times[0]
    grid = t0 + np.arange(int(np.floor((raw.times[-1] - t0) / cfg.dt + 1e-6)) + 1) * cfg.dt
    xy, yaw, vel, valid = resample_tracks(raw.times, raw.xy, raw.yaw, raw.valid, grid, vel=raw.vel)
    tracks = Tracks(xy, yaw, vel, valid, raw.size, raw.kind, raw.ids, grid)
    lanes, lane_polys, bare, edges, rings = parse_map(data, path)
    pieces = split_lanes(lanes, cfg.lane_piece_m, cfg.lane_spacing_m)
    index = {k: i for i, k in enumerate(tracks.ids)}
    ttp = meta.get("tracks_to_predict")
    candidates = None
    if isinstance(ttp, dict) and ttp:
        candidates = [index[str(v.get("track_id", k)) if isinstance(v, dict) else str(k)]
                      for k, v in ttp.items() if (str(v.get("track_id", k)) if isinstance(v, dict) else str(k)) in index]
    exclude = () if ego_as_target or sdc not in index else (index[sdc],)
    if rings:
        area_full = rings_area(rings)
    elif edges:
        area_full = None  # built per window from the road-edge arrangement
    else:
        area_full = lanes_union(lane_polys, bare)
    scene_id = str(meta.get("scenario_id", data.get("id", path.stem)))
    map_name = str(meta.get("map", ""))
    for start in window_starts(len(grid), cfg):
        for target in choose_targets(tracks, start, cfg, candidates, exclude):
            bounds = target_bounds(tracks, target, start, cfg)
            if area_full is None:
                pts = np.concatenate(lanes.centerlines) if len(lanes) else np.zeros((0, 2))
                area = area_from_edges(edges, pts, bounds)
            else:
                area = area_full
            yield build_scenario(tracks, target, start, cfg, lanes=pieces, area=area, source=SOURCE,
                                 scenario_id=f"{scene_id}/{tracks.ids[target]}/{start * cfg.dt:g}",
                                 map_name=map_name, bounds=bounds, presplit=True)


def load_scenarios(directory: str | Path, cfg: WindowConfig = DEFAULT_WINDOW, *,
                   ego_as_target: bool = False) -> list[Scenario]:
    """All scenarios of every pickle below ``directory``."""
    return [s for p in find_files(directory) for s in scenarios_from_file(p, cfg, ego_as_target=ego_as_target)]


# ----------------------------------------------------------------------------------- CLI seam
def add_prepare_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rectify prepare scenarionet``."""
    parser.add_argument("--dir", required=True, help="folder searched recursively for ScenarioNet *.pkl files")
    add_window_arguments(parser)
    parser.add_argument("--ego-as-target", action="store_true", help="also use the ego (sdc) as a target")


def prepare_splits(args: argparse.Namespace):
    """``PreparedSplits`` with the single split ``all`` (eval ``all``), scenarios generated lazily."""
    cfg = window_config_from_args(args)
    files = find_files(args.dir)  # fail early, before any writing
    ego = bool(getattr(args, "ego_as_target", False))

    def gen() -> Iterator[Scenario]:
        for p in files:
            yield from scenarios_from_file(p, cfg, ego_as_target=ego)

    config = {"dir": str(args.dir), "files": len(files), "ego_as_target": ego, **cfg.to_dict()}
    return _prepared_splits(SOURCE, {"all": _Lazy(gen)}, "all", config)


class _Lazy:
    """A re-iterable wrapper around a generator function (the storage may iterate twice)."""

    def __init__(self, fn):
        self._fn = fn

    def __iter__(self):
        return iter(self._fn())


def _prepared_splits(source: str, splits: dict, eval_split: str, config: dict):
    try:
        from rectify.scenarios.storage import PreparedSplits
    except ImportError:  # storage not built yet: a structurally identical stand-in
        from dataclasses import make_dataclass
        PreparedSplits = make_dataclass("PreparedSplits", ["source", "splits", "eval_split", "config"])
    return PreparedSplits(source=source, splits=splits, eval_split=eval_split, config=config)


__all__ = ["NUSCENES_EGO_SIZE", "SOURCE", "add_prepare_arguments", "find_files", "load_pickle", "load_scenarios",
           "parse_map", "parse_tracks", "prepare_splits", "scenarios_from_file"]
