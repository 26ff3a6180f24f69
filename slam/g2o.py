"""g2o pose-graph files (``VERTEX_SE2``/``EDGE_SE2``, ``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT``) <-> PoseGraph.

Reading parses with ``gtsam.readG2o`` (native, fast) and re-keys gtsam's plain integer ids ``i`` to the
project's keyframe keys ``X(i)`` (:func:`slam.graph.key`). gtsam's reader skips unknown records and
misreads short or non-numeric ones (silently, or with an unrelated exception), so a cheap pre-scan of the
text (:func:`scan_g2o`) checks every record first and raises :class:`~slam.errors.DatasetError` naming the
file, the line and the field.

Conventions are gtsam's (``gtsam.readG2o`` / ``gtsam.writeG2o``), so files round-trip with gtsam and
with SE-Sync's benchmark set:

- ``VERTEX_SE2 id x y theta``; ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33`` (information
  matrix upper triangle, order ``[x y theta]``, the same as gtsam's Pose2 tangent).
- ``VERTEX_SE3:QUAT id x y z qx qy qz qw`` (``quat_xyzw``); ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` and
  the 21 upper-triangle entries of the 6x6 information matrix in g2o's order ``[t(3) R(3)]``; gtsam's
  Pose3 tangent is ``[R(3) t(3)]``, so the blocks are swapped on the way in and out.
- An edge ``i -> j`` measures ``T_i_j`` = ``T_world_i^-1 @ T_world_j``.

g2o has no stamps: keyframe ``i`` gets stamp ``float(i)``. Edges between consecutive vertex ids (adjacent
in the sorted list of ids) get source ``odometry``, all others ``loop``.
"""

from __future__ import annotations

import logging
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import numpy.typing as npt

from slam import se3
from slam.errors import ConfigError, DatasetError
from slam.graph import PoseGraph, index_of, key
from slam.trajectory import atomic_write_text

log = logging.getLogger(__name__)

NDArrayF = npt.NDArray[np.float64]
NDArrayI = npt.NDArray[np.int64]


@dataclass(frozen=True)
class _Record:
    """Layout of one g2o record: its dimension, kind, id count and the names of its numeric fields."""

    is3d: bool
    is_edge: bool
    fields: tuple[str, ...]

    @property
    def n_ids(self) -> int:
        return 2 if self.is_edge else 1

    @property
    def n_tokens(self) -> int:
        return 1 + self.n_ids + len(self.fields)


def _info_names(n: int) -> tuple[str, ...]:
    return tuple(f"I{r + 1}{c + 1}" for r in range(n) for c in range(r, n))


_RECORDS: dict[str, _Record] = {
    "VERTEX_SE2": _Record(False, False, ("x", "y", "theta")),
    "EDGE_SE2": _Record(False, True, ("dx", "dy", "dtheta", *_info_names(3))),
    "VERTEX_SE3:QUAT": _Record(True, False, ("x", "y", "z", "qx", "qy", "qz", "qw")),
    "EDGE_SE3:QUAT": _Record(True, True, ("x", "y", "z", "qx", "qy", "qz", "qw", *_info_names(6))),
}
_TAGS_2D = "VERTEX_SE2 / EDGE_SE2"
_TAGS_3D = "VERTEX_SE3:QUAT / EDGE_SE3:QUAT"
#: g2o orders the Pose3 information [t R]; gtsam's tangent is [R t]. The permutation is its own inverse.
_G2O_FROM_GTSAM_3D = np.array([3, 4, 5, 0, 1, 2])
#: Largest vertex id: keyframe keys X(i) hold the index in a gtsam Symbol's 56 index bits.
_MAX_ID = 2**56 - 1
#: A quaternion shorter than this cannot be normalized (gtsam normalizes every other one).
_MIN_QUAT_NORM = 1e-6


@dataclass
class G2oScan:
    """What the pre-scan found: dimension, vertex and edge ids (in file order) and their line numbers."""

    is3d: bool
    vertex_ids: NDArrayI
    vertex_lines: NDArrayI
    edge_ids: NDArrayI
    """(M,2) ``[i, j]`` per edge, in file order (the order of gtsam's factors)."""
    edge_lines: NDArrayI


@dataclass
class G2oWriteSummary:
    """What :func:`write_g2o` wrote, and the factors it left out (not g2o edges), counted per source."""

    n_vertices: int
    n_edges: int
    skipped: dict[str, int] = field(default_factory=dict)


# --- reading --------------------------------------------------------------------------------------------

def scan_g2o(text: str, path: object = "g2o") -> G2oScan:
    """Check every record of a g2o file's ``text`` and detect 2D vs 3D; ``path`` names it in errors.

    Checks: known tag (2D and 3D not mixed), number of fields, ids are non-negative integers, values are
    finite numbers, quaternions are not zero, information matrices are positive definite, no duplicate
    vertex, no self-loop, and either every id used by an edge has a VERTEX line or none has. Blank lines and
    lines starting with ``#`` are skipped. Cost: about one string split and one float conversion per field
    (~25 ms for sphere2500's 7449 records), the same order as ``gtsam.readG2o`` itself.
    """
    rows: dict[str, list[list[str]]] = {t: [] for t in _RECORDS}
    linenos: dict[str, list[int]] = {t: [] for t in _RECORDS}
    n_tokens = {t: r.n_tokens for t, r in _RECORDS.items()}
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        tag = parts[0]
        bucket = rows.get(tag)
        if bucket is None:
            if tag.startswith("#"):
                continue
            raise DatasetError(
                f"{path} line {lineno}: unknown g2o record {tag[:40]!r}; expected {_TAGS_2D} (2D) or "
                f"{_TAGS_3D} (3D) (landmark, FIX and TORO records are not supported)"
            )
        if len(parts) != n_tokens[tag]:
            rec = _RECORDS[tag]
            raise DatasetError(
                f"{path} line {lineno}: {tag} needs {rec.n_tokens - 1} fields ({'i j' if rec.is_edge else 'id'} "
                f"{' '.join(rec.fields[:9])}{' ...' if len(rec.fields) > 9 else ''}), got {len(parts) - 1}"
            )
        bucket.append(parts)
        linenos[tag].append(lineno)

    first = {t: ls[0] for t, ls in linenos.items() if ls}
    if not first:
        raise DatasetError(f"{path}: no g2o records; expected {_TAGS_2D} (2D) or {_TAGS_3D} (3D) lines")
    is3d = _RECORDS[min(first, key=first.__getitem__)].is3d
    other = [ln for t, ln in first.items() if _RECORDS[t].is3d != is3d]
    if other:
        lineno = min(other)
        raise DatasetError(
            f"{path} line {lineno}: {'2D' if is3d else '3D'} record in a {'3D' if is3d else '2D'} file; a file "
            f"holds either {_TAGS_2D} or {_TAGS_3D} records, not both"
        )

    vtag, etag = ("VERTEX_SE3:QUAT", "EDGE_SE3:QUAT") if is3d else ("VERTEX_SE2", "EDGE_SE2")
    v_ids, v_vals = _parse(rows[vtag], linenos[vtag], _RECORDS[vtag], path)
    e_ids, e_vals = _parse(rows[etag], linenos[etag], _RECORDS[etag], path)
    vertex_lines = np.array(linenos[vtag], dtype=np.int64)
    edge_lines = np.array(linenos[etag], dtype=np.int64)
    if is3d:
        _check_quats(v_vals[:, 3:7], vertex_lines, path, vtag)
        _check_quats(e_vals[:, 3:7], edge_lines, path, etag)
        _check_information(e_vals[:, 7:], 6, edge_lines, path)
    else:
        _check_information(e_vals[:, 3:], 3, edge_lines, path)
    vertex_ids = v_ids.reshape(-1)
    _check_ids(vertex_ids, vertex_lines, e_ids, edge_lines, path)
    return G2oScan(is3d, vertex_ids, vertex_lines, e_ids, edge_lines)


def _parse(rows: list[list[str]], linenos: list[int], rec: _Record, path: object) -> tuple[NDArrayI, NDArrayF]:
    """Ids (N, n_ids) int64 and numeric fields (N, len(fields)) float64 of one record type.

    One vectorized conversion each; only when it fails, a slow pass finds the line and field to blame.
    """
    if not rows:
        return np.zeros((0, rec.n_ids), dtype=np.int64), np.zeros((0, len(rec.fields)))
    k = 1 + rec.n_ids
    id_names = ("i", "j") if rec.is_edge else ("id",)
    try:
        ids = np.array([r[1:k] for r in rows], dtype=np.int64)
    except (ValueError, OverflowError):
        ids = np.full((len(rows), rec.n_ids), -1, dtype=np.int64)
    if np.any(ids < 0) or np.any(ids > _MAX_ID):
        for lineno, row in zip(linenos, rows):
            for tok, name in zip(row[1:k], id_names):
                if not (tok.isascii() and tok.isdigit()) or int(tok) > _MAX_ID:
                    raise DatasetError(
                        f"{path} line {lineno} field {name}: expected an integer id in 0..{_MAX_ID}, got {tok!r}"
                    )
        raise DatasetError(f"{path}: ids could not be read as integers")  # pragma: no cover
    try:
        vals = np.array([r[k:] for r in rows], dtype=np.float64)
    except ValueError:
        for lineno, row in zip(linenos, rows):
            for tok, name in zip(row[k:], rec.fields):
                try:
                    float(tok)
                except ValueError:
                    raise DatasetError(f"{path} line {lineno} field {name}: expected a number, got {tok!r}") from None
        raise  # pragma: no cover - numpy refused a row that float() accepts
    nonfinite = ~np.isfinite(vals)
    if nonfinite.any():
        r, c = (int(v) for v in np.argwhere(nonfinite)[0])
        raise DatasetError(
            f"{path} line {linenos[r]} field {rec.fields[c]}: value is not finite ({rows[r][k + c]!r})"
        )
    return ids, vals


def _check_quats(q_xyzw: NDArrayF, lines: NDArrayI, path: object, tag: str) -> None:
    bad = np.flatnonzero(np.linalg.norm(q_xyzw, axis=1) < _MIN_QUAT_NORM)
    if len(bad):
        raise DatasetError(
            f"{path} line {lines[bad[0]]}: {tag} quaternion qx qy qz qw is (nearly) zero; expected a unit "
            "quaternion"
        )


def _check_information(upper: NDArrayF, n: int, lines: NDArrayI, path: object) -> None:
    """Every edge's information matrix (given as its row-major upper triangle) is positive definite."""
    if len(upper) == 0:
        return
    r, c = np.triu_indices(n)
    info = np.zeros((len(upper), n, n))
    info[:, r, c] = upper
    info[:, c, r] = upper
    bad = np.flatnonzero(np.linalg.eigvalsh(info)[:, 0] <= 0.0)
    if len(bad):
        raise DatasetError(
            f"{path} line {lines[bad[0]]}: edge information matrix is not positive definite (smallest "
            f"eigenvalue {np.linalg.eigvalsh(info[bad[0]])[0]:.3g}); expected the upper triangle of a "
            f"symmetric positive definite {n}x{n} matrix"
        )


def _check_ids(vertex_ids: NDArrayI, vertex_lines: NDArrayI, edge_ids: NDArrayI, edge_lines: NDArrayI,
               path: object) -> None:
    uniq, first, counts = np.unique(vertex_ids, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = int(uniq[np.flatnonzero(counts > 1)[0]])
        lines = vertex_lines[vertex_ids == dup]
        raise DatasetError(f"{path} line {lines[1]}: vertex {dup} defined again (first on line {lines[0]})")
    loops = np.flatnonzero(edge_ids[:, 0] == edge_ids[:, 1])
    if len(loops):
        raise DatasetError(f"{path} line {edge_lines[loops[0]]}: edge from vertex {edge_ids[loops[0], 0]} to itself")
    if len(vertex_ids):
        missing = ~np.isin(edge_ids, vertex_ids)
        if missing.any():
            r, c = (int(v) for v in np.argwhere(missing)[0])
            raise DatasetError(
                f"{path} line {edge_lines[r]}: edge refers to vertex {edge_ids[r, c]}, which has no VERTEX line; "
                "add it, or remove every VERTEX line to have initial poses composed along the edges"
            )


def read_g2o(path: str | os.PathLike[str]) -> PoseGraph:
    """Read a 2D or 3D g2o file into a :class:`PoseGraph` (Pose2 or Pose3 values, Between factors).

    Keyframe ``i`` (key ``X(i)``, stamp ``float(i)``) is vertex ``i``. Files without VERTEX lines (SE-Sync's
    CSAIL, manhattan, kitti_05) get initial poses composed along the edges in file order from identity, as
    ``gtsam.readG2o`` does for 2D; 3D is filled here the same way. No prior is added: fix the gauge yourself
    (``pg.add_prior`` or a ``PriorFactorPose2`` through ``pg.add``).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p}: cannot read g2o file ({e})") from None
    scan = scan_g2o(text, p)
    graph, values = gtsam.readG2o(str(p), scan.is3d)
    if graph.size() != len(scan.edge_ids):
        raise DatasetError(  # pragma: no cover - the pre-scan accepts only what gtsam reads
            f"{p}: gtsam.readG2o read {graph.size()} edges where the file holds {len(scan.edge_ids)}"
        )
    return _to_pose_graph(graph, values, scan, p)


def _to_pose_graph(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, scan: G2oScan, path: Path) -> PoseGraph:
    """Re-key gtsam's integer ids ``i`` to ``X(i)``; label consecutive-id edges ``odometry``, others ``loop``."""
    ids = np.unique(np.concatenate([scan.vertex_ids, scan.edge_ids.reshape(-1)]))
    rank = {int(i): r for r, i in enumerate(ids)}
    pg = PoseGraph(is3d=scan.is3d)
    if scan.is3d and len(scan.vertex_ids) == 0:
        values = _compose_along_edges(graph)
        log.info("%s: no VERTEX lines; %d initial poses composed along the edges", path, values.size())
    elif not scan.is3d and len(scan.vertex_ids) == 0:
        log.info("%s: no VERTEX lines; gtsam.readG2o composed %d initial poses along the edges", path, values.size())
    at = values.atPose3 if scan.is3d else values.atPose2
    keys = {int(i): key(int(i)) for i in ids}
    for i, k in keys.items():
        # PoseGraph.add_keyframe takes a 4x4 (Pose3) only; insert the native value for both dimensions.
        pg.stamps[i] = float(i)
        pg.initial.insert(k, at(i))
    between = gtsam.BetweenFactorPose3 if scan.is3d else gtsam.BetweenFactorPose2
    for n in range(graph.size()):
        f: Any = graph.at(n)  # gtsam.readG2o gives BetweenFactorPose2/3 only
        i, j = f.keys()
        noise = f.noiseModel()
        source = "odometry" if abs(rank[i] - rank[j]) == 1 else "loop"
        pg.add(between(keys[i], keys[j], f.measured(), noise), source, base_noise=noise)
    return pg


def _compose_along_edges(graph: gtsam.NonlinearFactorGraph) -> gtsam.Values:
    """Initial Pose3 for an edge-only graph: for each edge in order, place the unknown end (identity if both)."""
    out = gtsam.Values()
    for n in range(graph.size()):
        f: Any = graph.at(n)  # BetweenFactorPose3 only (3D gtsam.readG2o)
        i, j = (int(k) for k in f.keys())
        T_i_j = f.measured()
        if not out.exists(i) and not out.exists(j):
            out.insert(i, gtsam.Pose3())
        if not out.exists(j):
            out.insert(j, out.atPose3(i).compose(T_i_j))
        elif not out.exists(i):
            out.insert(i, out.atPose3(j).compose(T_i_j.inverse()))
    return out


# --- writing --------------------------------------------------------------------------------------------

def write_g2o(pg: PoseGraph, values: gtsam.Values, path: str | os.PathLike[str]) -> G2oWriteSummary:
    """Write ``values`` of every keyframe as vertices and every Between factor of ``pg`` as an edge.

    Ids are keyframe indices (``i`` for key ``X(i)``), not gtsam symbol integers. Only ``BetweenFactorPose2``
    / ``BetweenFactorPose3`` between keyframes are g2o edges: priors, GNSS, tag and every other factor have
    no g2o record and are left out, counted per source in the returned summary. A robust noise model is
    written as its Gaussian base (``FactorInfo.base_noise``). Stamps are not written (g2o has none). The
    file is written atomically (temporary file, then rename), with full float precision (``repr``), unlike
    ``gtsam.writeG2o``'s 6 digits.
    """
    kf = pg.keyframe_indices()
    lines: list[str] = []
    for i in kf:
        if not values.exists(key(i)):
            raise ConfigError(f"write_g2o: values hold no pose for keyframe {i}")
    if pg.is3d:
        T = np.stack([values.atPose3(key(i)).matrix() for i in kf]) if kf else np.zeros((0, 4, 4))
        q_xyzw = se3.R_to_quat_xyzw(T[:, :3, :3]) if kf else np.zeros((0, 4))
        for i, T_world_i, q in zip(kf, T, q_xyzw):
            lines.append(f"VERTEX_SE3:QUAT {i} {_fmt(T_world_i[:3, 3])} {_fmt(q)}")
    else:
        for i in kf:
            p2 = values.atPose2(key(i))
            lines.append(f"VERTEX_SE2 {i} {_fmt([p2.x(), p2.y(), p2.theta()])}")

    skipped: Counter[str] = Counter()
    # (i, j, measurement as a 4x4 T_i_j (3D) or [dx dy dtheta] (2D), information in gtsam's order)
    edges: list[tuple[int, int, NDArrayF, NDArrayF]] = []
    for n, info in enumerate(pg.factors):
        f = pg.graph.at(n)
        z_arr: NDArrayF
        if pg.is3d and isinstance(f, gtsam.BetweenFactorPose3):
            z_arr = np.asarray(f.measured().matrix(), dtype=np.float64)
        elif not pg.is3d and isinstance(f, gtsam.BetweenFactorPose2):
            z2 = f.measured()
            z_arr = np.array([z2.x(), z2.y(), z2.theta()])
        else:
            skipped[info.source] += 1
            continue
        if not all(gtsam.Symbol(k).chr() == ord("x") for k in info.keys):
            skipped[info.source] += 1
            continue
        i, j = (index_of(k) for k in info.keys)
        if i not in pg.stamps or j not in pg.stamps:
            raise ConfigError(f"write_g2o: factor {n} ({info.source}) connects x{i} and x{j}, not both keyframes")
        model = info.base_noise if info.base_noise is not None else f.noiseModel()
        edges.append((i, j, z_arr, _information(model, n)))
    if pg.is3d and edges:
        M = np.stack([z for _, _, z, _ in edges])
        q_xyzw = se3.R_to_quat_xyzw(M[:, :3, :3])
        upper = np.triu_indices(6)
        perm = np.ix_(_G2O_FROM_GTSAM_3D, _G2O_FROM_GTSAM_3D)
        for (i, j, _, information), M_i_j, q in zip(edges, M, q_xyzw, strict=True):
            lines.append(f"EDGE_SE3:QUAT {i} {j} {_fmt(M_i_j[:3, 3])} {_fmt(q)} {_fmt(information[perm][upper])}")
    elif edges:
        upper = np.triu_indices(3)
        for i, j, dxyt, information in edges:
            lines.append(f"EDGE_SE2 {i} {j} {_fmt(dxyt)} {_fmt(information[upper])}")
    n_edges = len(edges)
    atomic_write_text(Path(path), "\n".join(lines) + "\n")
    return G2oWriteSummary(len(kf), n_edges, dict(skipped))


def _information(model: gtsam.noiseModel.Base, n: int) -> NDArrayF:
    """Information matrix of a Gaussian (or robust-wrapped Gaussian) noise model, in gtsam's tangent order."""
    if isinstance(model, gtsam.noiseModel.Robust):
        model = model.noise()
    if not isinstance(model, gtsam.noiseModel.Gaussian) or isinstance(model, gtsam.noiseModel.Constrained):
        raise ConfigError(f"write_g2o: factor {n} has a {type(model).__name__} noise model; g2o needs a finite "
                          "Gaussian information matrix")
    R = np.asarray(model.R(), dtype=np.float64)
    return R.T @ R


def _fmt(a: npt.ArrayLike) -> str:
    return " ".join(repr(float(x)) for x in np.asarray(a, dtype=np.float64).reshape(-1))
