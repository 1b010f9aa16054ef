"""Stanford 3D Scanning Repository range scans (Cyberware 3030MS laser triangulation) with their alignment.

A folder holds the scans as PLY (metres, in each scan's scanner frame) and a ``.conf`` file, e.g. the bunny's
``bun.conf``: ``bmesh <file> tx ty tz qx qy qz qw`` per scan; the ``camera`` line is a viewing camera and is
ignored. Pose convention (checked numerically in shared/data/PROVENANCE.md, section 1): scan points go to the
common frame by ``p = R(q)^T p_scan + t`` with R(q) the rotation of the scalar-last unit quaternion, so
T_world_scanner has rotation R(q)^T and translation t.

View direction. The 3030 sweeps a laser stripe across the object on a linear stage, so all rays are parallel:
every point is seen along the same scanner-frame direction. The scanner sits on the +z side and looks along
-z, so the view direction (scanner -> point) is (0, 0, -1). Checked on the bunny in the bun_zipper frame:
- Outward normals of bun_zipper.ply (face winding; 87.6 % point away from the centroid), taken at the nearest
  vertex of every 5th scan point and rotated into each scan's frame, have n_z > 0 for 97.3 % (bun000),
  97.4 % (bun045), 97.2 % (bun090), 97.9 % (top2) and 98.3 % (chin) of the points within 1 mm of the mesh:
  the measured surfaces face +z.
- In 2 mm x 2 mm columns along the scanner's z where the reference mesh is at least 1 cm deep, 88-91 % of
  the scan points lie within 2 mm of the mesh's largest z in that column and 0.0 % near its smallest z
  (bun000, bun045, bun180, top2, ear_back): each scan holds the surface nearest to +z, the one a scanner
  looking along -z sees.

Noise (estimates, not a published specification): sigma_axial 0.2 mm, sigma_lateral 0.25 mm (half the 0.5 mm
stage increment ``echo_lgincr`` of the scan headers). Override with ``sigma_axial_m`` / ``sigma_lateral_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusion.poses import rigid_transform, rotation_from_quaternion
from ingest.datasets import FloatArray, Selection, check_folder, check_selection
from ingest.errors import DatasetError
from ingest.frames import PointSetFrame
from ingest.noise import LaserNoise
from ingest.ply import read_ply_points

SENSOR_ID = "stanford-cyberware"
# Direction from the scanner towards every point, in the scanner frame (all rays parallel; see the docstring).
VIEW_DIRECTION: tuple[float, float, float] = (0.0, 0.0, -1.0)
DEFAULT_SIGMA_AXIAL_M = 0.0002  # estimate
DEFAULT_SIGMA_LATERAL_M = 0.00025  # estimate: half the 0.5 mm sample spacing


@dataclass(frozen=True)
class _Scan:
    name: str
    ply_path: Path
    pose: FloatArray


def has_bmesh_lines(path: Path) -> bool:
    """Whether ``path`` is a readable text file with at least one ``bmesh`` line (a Stanford .conf)."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return False
    return any(line.split()[:1] == ["bmesh"] for line in text.splitlines())


def find_conf(folder: Path) -> Path | None:
    """The one ``*.conf`` with bmesh lines in ``folder`` or its ``data/`` subfolder, None if there is none."""
    for where in (folder, folder / "data"):
        candidates = sorted(path for path in where.glob("*.conf") if path.is_file() and has_bmesh_lines(path))
        if len(candidates) > 1:
            names = ", ".join(path.name for path in candidates)
            raise DatasetError(f"{where}: several .conf files with bmesh lines ({names}); pass conf= to pick one")
        if candidates:
            return candidates[0]
    return None


class StanfordScans(Selection[_Scan, PointSetFrame]):
    """Re-iterable PointSetFrames, one per ``bmesh`` line of a Stanford ``.conf``, in the file's order.

    Built eagerly: the .conf is parsed and every PLY it names must exist (DatasetError naming the conf line
    otherwise). Scans are read while iterating: points (N, 3) in the scanner frame, view directions (N, 3)
    all ``VIEW_DIRECTION``, pose T_world_scanner (4, 4), timestamp = seq = the scan's index.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        conf: str | Path | None = None,
        sigma_axial_m: float = DEFAULT_SIGMA_AXIAL_M,
        sigma_lateral_m: float = DEFAULT_SIGMA_LATERAL_M,
        every: int = 1,
        limit: int | None = None,
    ) -> None:
        check_selection(every, limit)
        self.path = check_folder(path)
        self.noise = LaserNoise(sigma_axial_m=sigma_axial_m, sigma_lateral_m=sigma_lateral_m)
        if conf is not None:
            conf_path = Path(conf) if Path(conf).is_absolute() else self.path / conf
            if not conf_path.is_file():
                raise DatasetError(f"{conf_path}: .conf file does not exist")
        else:
            found = find_conf(self.path)
            if found is None:
                raise DatasetError(f"{self.path}: no *.conf file with 'bmesh' lines (Stanford scan layout)")
            conf_path = found
        self.conf_path = conf_path
        self._entries = read_conf(conf_path)[::every][:limit]

    @property
    def names(self) -> list[str]:
        """File names of the scans this iterable yields, in order."""
        return [scan.name for scan in self._entries]

    def _read(self, index: int, entry: _Scan) -> PointSetFrame:
        points = read_ply_points(entry.ply_path)
        return PointSetFrame(
            points=points,
            view_directions=np.tile(np.array(VIEW_DIRECTION), (len(points), 1)),
            pose=entry.pose.copy(),
            timestamp=float(index),
            seq=index,
            sensor_id=SENSOR_ID,
            noise=self.noise,
        )


def read_conf(path: Path) -> list[_Scan]:
    """The scans of a Stanford .conf: file (relative to the conf's folder) and T_world_scanner (4, 4)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from None
    scans: list[_Scan] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        words = line.split()
        if not words or words[0].startswith("#") or words[0] == "camera":
            continue
        where = f"{path}, line {lineno}"
        if words[0] != "bmesh":
            raise DatasetError(f"{where}: unknown directive {words[0]!r} (expected 'bmesh' or 'camera')")
        if len(words) != 9:
            raise DatasetError(f"{where}: expected 'bmesh <file> tx ty tz qx qy qz qw', got {line.strip()!r}")
        try:
            tx, ty, tz, qx, qy, qz, qw = (float(word) for word in words[2:])
        except ValueError:
            raise DatasetError(f"{where}: not a number in {line.strip()!r}") from None
        translation = np.array([tx, ty, tz])
        if not np.isfinite(translation).all():
            raise DatasetError(f"{where}: translation is not finite")
        ply_path = path.parent / words[1]
        if not ply_path.is_file():
            raise DatasetError(f"{where}: names {words[1]!r}, but {ply_path} does not exist")
        # p_world = R(q)^T p_scan + t (PROVENANCE.md, section 1).
        rotation = rotation_from_quaternion([qx, qy, qz, qw], where, error=DatasetError).T
        scans.append(_Scan(words[1], ply_path, rigid_transform(rotation, translation)))
    if not scans:
        raise DatasetError(f"{path}: no 'bmesh' lines")
    return scans
