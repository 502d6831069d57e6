"""The motion database: a folder of BVH clips, indexed, with its known corrections.

The reader (:mod:`solver.bvh`) is faithful to each file; this module applies what is
known about a database so that clips come out in SI units and true time:

* the skeleton convention of each clip, found by its joint names, gives the length
  unit and whether frame 1 is a reference T-pose (dropped here);
* per-clip corrections fix headers known to be wrong (16_01/16_02 say 30 fps; their
  frames are 120 fps: the flight phases only fit gravity at that rate);
* behaviour labels come from ``MANIFEST.tsv`` when present, else the folder name.

The index (frames, fps, duration, skeleton signature, detected contact phases) is cached
outside the database folder, which may be read-only, and each entry is recomputed only
when its file's size or modification time changes.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path, PurePosixPath

import torch
from filelock import FileLock

from solver.asf import read_asf_amc
from solver.bvh import BVHError, read_bvh
from solver.contacts import ContactPhase, contact_phases
from solver.deepmimic import read_deepmimic
from solver.kinematics import end_site_positions, forward_kinematics
from solver.motion import Motion
from solver.preprocess import continue_half_turns
from solver.skeleton import Skeleton

INDEX_VERSION = 4
CMU_ASF_UNIT = 0.0254 / 0.45  # metres per CMU ASF length unit ("length 0.45", inches)
ASSUMED_STANDING_HEIGHT = 1.70  # metres, to guess the unit of an unknown skeleton


@dataclass(frozen=True)
class Convention:
    """A skeleton convention of BVH files: how to read their numbers.

    name: short id; marker_joints: joint names that identify it; length_unit: metres per
    file unit; tpose_first_frame: frame 1 is a reference pose, not motion;
    blend_in_frames: the frames after it that the converter blends in from that pose.
    """

    name: str
    description: str
    marker_joints: frozenset[str]
    length_unit: float
    tpose_first_frame: bool
    blend_in_frames: int = 0


CONVENTIONS: tuple[Convention, ...] = (
    Convention(
        "cgspeed-daz",
        "43-joint DAZ-friendly BVH of the CMU database (fingers, no toes)",
        frozenset({"hip", "abdomen", "chest", "lFoot", "rFoot"}),
        # About 1 cm per unit; flight phases give -9.05..-9.45 m/s^2 at this scale
        # (the converter rescaled root translation per subject).
        0.01,
        True,
        # Measured on all 32 clips: the 4 frames after the T-pose move some joint by
        # 0.37-0.56, 0.31-0.66, 0.20-0.34 and 0.09-0.15 rad per frame (a blend from the
        # T-pose; the clips' median step is 0.015-0.09 rad), and the feet rise 5-10 cm
        # through them: a start pose taken there stood in the ground.
        blend_in_frames=4,
    ),
    Convention(
        "cmu-asf-bvh",
        "31-joint BVH with CMU ASF bone names",
        frozenset({"lfemur", "ltibia", "lfoot", "lowerback", "thorax"}),
        CMU_ASF_UNIT,
        False,
    ),
    Convention(
        "cmu-31",
        "31-joint CMU BVH with MotionBuilder-style names (LeftHip, Chest2)",
        frozenset({"LHipJoint", "LeftHip", "LeftKnee", "LeftAnkle", "Chest2"}),
        CMU_ASF_UNIT,
        False,
    ),
    Convention(
        "cgspeed-mb",
        "31-joint MotionBuilder-friendly BVH of the CMU database (LeftUpLeg, Spine1)",
        frozenset({"LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "Spine1"}),
        CMU_ASF_UNIT,
        True,
    ),
    # DeepMimic humanoid3d motions (JSON, read by solver.deepmimic), and BVH files
    # written on their skeleton: metres, no T-pose.
    Convention(
        "deepmimic-humanoid3d",
        "DeepMimic humanoid3d JSON clips (13 moving joints, revolute knees and elbows)",
        frozenset({"chest", "neck", "left_hip", "left_knee", "left_ankle"}),
        1.0,
        False,
    ),
)
DEEPMIMIC_CONVENTION = CONVENTIONS[-1]
# DeepMimic motion files and their character: JSON with this suffix; the bytes of one
# read to tell a character from a motion.
DEEPMIMIC_SUFFIX = ".txt"
CHARACTER_OPENING = 256
# A DeepMimic clip whose stem a BVH or AMC clip has: its id is the stem with this.
DEEPMIMIC_ID_SUFFIX = "-deepmimic"

# CMU ASF/AMC originals, read by solver.asf (after the BVH conventions: a BVH file with
# the same joint names is "cmu-asf-bvh"). Each subject's skeleton is its own ASF file.
AMC_CONVENTION = Convention(
    "cmu-asf-amc",
    "CMU ASF/AMC originals (31 joints named after the ASF bones, root 'hip')",
    frozenset({"lfemur", "ltibia", "lfoot", "lowerback", "thorax"}),
    CMU_ASF_UNIT,
    False,
)


@dataclass(frozen=True)
class ClipCorrection:
    """A known error in one clip's file: the true frame rate, and why."""

    fps: float
    reason: str


CLIP_CORRECTIONS: Mapping[str, ClipCorrection] = {
    clip: ClipCorrection(
        120.0,
        "header says 30 fps, but flight phases fit gravity only at 120 fps "
        "(-0.63 m/s^2 at 30 fps, about -10 at 120)",
    )
    for clip in ("16_01", "16_02")
}

# AMC files carry no frame rate: CMU captured at 120 fps, except where a source says.
AMC_FPS = 120.0
AMC_RATE_CORRECTIONS: Mapping[str, ClipCorrection] = {
    clip: ClipCorrection(60.0, "60 fps per the source's metadata (RFC: mocap_fr = 60)")
    for clip in ("88_01", "90_08")
}


class ClipNotFoundError(KeyError):
    """No clip with that id in the database."""


@dataclass(frozen=True)
class ClipRecord:
    """One indexed clip, after the database's corrections.

    path: relative to the database root (POSIX); frames: motion frames (a T-pose frame
    and the frames blended in from it excluded); fps and duration: true rate and
    seconds; contacts: detected phases.
    """

    id: str
    path: str
    behavior: str
    convention: str
    joints: int
    frames: int
    fps: float
    duration: float
    header_frames: int
    header_frame_time: float
    length_unit: float
    tpose_dropped: bool
    skeleton_signature: str
    corrections: tuple[str, ...] = ()
    contacts: tuple[ContactPhase, ...] = field(default=())

    def to_json(self) -> dict[str, object]:
        return asdict(self)

    @staticmethod
    def from_json(data: Mapping[str, object]) -> ClipRecord:
        values = dict(data)
        contacts = values.pop("contacts", ())
        corrections = values.pop("corrections", ())
        return ClipRecord(
            **values,  # type: ignore[arg-type]
            corrections=tuple(corrections),  # type: ignore[arg-type]
            contacts=tuple(ContactPhase(**c) for c in contacts),  # type: ignore[attr-defined]
        )


def find_convention(skeleton: Skeleton) -> Convention | None:
    """The known convention whose marker joints the skeleton has, if any."""
    names = set(skeleton.names)
    for convention in CONVENTIONS:
        if convention.marker_joints <= names:
            return convention
    return None


def estimate_length_unit(skeleton: Skeleton) -> float:
    """Metres per unit for an unknown skeleton, taking its rest pose as a 1.70 m person."""
    zeros = torch.zeros(skeleton.num_channels, dtype=torch.float64)
    pose = forward_kinematics(skeleton, zeros)
    points = torch.cat((pose.position, end_site_positions(skeleton, pose)), dim=0)
    height = float(points[:, 1].max() - points[:, 1].min())
    if height <= 0:
        raise ValueError("cannot estimate the length unit of a skeleton with no height")
    return ASSUMED_STANDING_HEIGHT / (height / skeleton.length_unit)


def read_manifest(root: Path) -> dict[str, str]:
    """``MANIFEST.tsv`` (columns ``path`` and ``behavior``) as path -> behaviour label."""
    manifest = root / "MANIFEST.tsv"
    if not manifest.is_file():
        return {}
    with manifest.open(newline="", encoding="utf-8") as handle:
        rows = csv.DictReader(handle, delimiter="\t")
        return {r["path"]: r["behavior"] for r in rows if r.get("path") and r.get("behavior")}


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lowdim"


class MotionDatabase:
    """A folder of BVH clips with a cached index.

    root: the database folder; cache_dir: where the index cache lives (default
    ``$XDG_CACHE_HOME/lowdim``); length_units: per-convention overrides of the length
    unit in metres per file unit, e.g. ``{"cgspeed-daz": 0.0106}``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        cache_dir: str | os.PathLike[str] | None = None,
        length_units: Mapping[str, float] | None = None,
    ) -> None:
        self.root = Path(root).resolve()
        if not self.root.is_dir():
            raise FileNotFoundError(f"motion database folder {self.root} does not exist")
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.length_units = dict(length_units or {})
        unknown = set(self.length_units) - {c.name for c in CONVENTIONS}
        if unknown:
            raise ValueError(f"unknown conventions in length_units: {', '.join(sorted(unknown))}")
        self._records: dict[str, ClipRecord] | None = None

    # -- paths -------------------------------------------------------------------------

    def safe_path(self, relative: str) -> Path:
        """``relative`` inside the database; ``ValueError`` for anything that escapes it."""
        pure = PurePosixPath(relative.replace("\\", "/"))
        if pure.is_absolute() or ".." in pure.parts or "\x00" in relative or not pure.parts:
            raise ValueError(
                f"clip path {relative!r} must be relative and stay inside the database"
            )
        path = (self.root / pure).resolve()
        if not path.is_relative_to(self.root):
            raise ValueError(f"clip path {relative!r} leaves the database folder")
        return path

    def clip_files(self) -> list[str]:
        """Relative POSIX paths of every BVH, AMC and DeepMimic motion file (a ``.txt``
        file that is not a character, :func:`is_deepmimic_character`), sorted."""
        files = [
            p
            for p in self.root.rglob("*")
            if p.is_file()
            and (
                p.suffix.lower() in (".bvh", ".amc")
                or (p.suffix.lower() == DEEPMIMIC_SUFFIX and not is_deepmimic_character(p))
            )
        ]
        return sorted(p.relative_to(self.root).as_posix() for p in files)

    # -- index -------------------------------------------------------------------------

    @property
    def cache_file(self) -> Path:
        key = hashlib.sha1(str(self.root).encode()).hexdigest()[:16]
        return self.cache_dir / f"index-{key}.json"

    def _settings_key(self) -> str:
        return json.dumps({"version": INDEX_VERSION, "units": self.length_units}, sort_keys=True)

    def _load_cache(self) -> dict[str, dict[str, object]]:
        try:
            data = json.loads(self.cache_file.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        if not isinstance(data, dict) or data.get("settings") != self._settings_key():
            return {}
        entries = data.get("entries")
        return entries if isinstance(entries, dict) else {}

    def _save_cache(self, entries: Mapping[str, object]) -> None:
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"settings": self._settings_key(), "entries": entries})
        fd, tmp = tempfile.mkstemp(dir=self.cache_dir, prefix=".index-")
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp, self.cache_file)

    def index(self) -> list[ClipRecord]:
        """Every clip of the database, sorted by id; files that fail to parse are skipped
        (see :meth:`errors`)."""
        return sorted(self._index().values(), key=lambda r: r.id)

    def errors(self) -> dict[str, str]:
        """Files that could not be indexed: relative path -> reason."""
        self._index()
        return dict(self._errors)

    def _index(self) -> dict[str, ClipRecord]:
        if self._records is not None:
            return self._records
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        with FileLock(str(self.cache_file) + ".lock", timeout=600):
            cached = self._load_cache()
            entries: dict[str, object] = {}
            records: list[ClipRecord] = []
            self._errors: dict[str, str] = {}
            files = self.clip_files()
            ids = _clip_ids(files)
            for rel in files:
                fingerprint = _fingerprint(self.root / rel)
                hit = cached.get(rel)
                if isinstance(hit, dict) and hit.get("fingerprint") == fingerprint:
                    entries[rel] = hit
                    if "error" in hit:
                        self._errors[rel] = str(hit["error"])
                    else:
                        records.append(ClipRecord.from_json(hit["record"]))  # type: ignore[arg-type]
                    continue
                try:
                    record = self._make_record(rel, ids[rel])
                except (BVHError, ValueError) as exc:
                    self._errors[rel] = str(exc)
                    entries[rel] = {"fingerprint": fingerprint, "error": str(exc)}
                    continue
                entries[rel] = {"fingerprint": fingerprint, "record": record.to_json()}
                records.append(record)
            if entries != cached:
                self._save_cache(entries)
        labels = read_manifest(self.root)
        self._records = {
            r.id: replace(
                r, behavior=labels.get(r.path) or PurePosixPath(r.path).parent.name or "unlabelled"
            )
            for r in records
        }
        return self._records

    # -- clips -------------------------------------------------------------------------

    def get(self, clip_id: str) -> ClipRecord:
        """The record of ``clip_id``; :class:`ClipNotFoundError` otherwise."""
        records = self._index()
        if clip_id not in records:
            raise ClipNotFoundError(f"no clip {clip_id!r} in the database at {self.root}")
        return records[clip_id]

    def load(self, clip_id: str) -> Motion:
        """The clip in SI units and true time, T-pose frame dropped."""
        record = self.get(clip_id)
        return load_corrected(self.safe_path(record.path), clip_id, self.length_units).motion

    def _make_record(self, rel: str, clip_id: str) -> ClipRecord:
        return make_record(self.safe_path(rel), rel, clip_id, self.length_units)


@dataclass(frozen=True)
class CorrectedClip:
    """A clip after the database corrections, with what was done to it."""

    motion: Motion
    convention: Convention | None
    notes: tuple[str, ...]
    header_frames: int
    header_frame_time: float


def paired_asf(amc: Path) -> Path:
    """The skeleton of an AMC file: the one ASF file in its folder."""
    skeletons = sorted(p for p in amc.parent.glob("*") if p.suffix.lower() == ".asf")
    if len(skeletons) != 1:
        raise ValueError(
            f"{amc.name}: its folder must hold exactly one ASF skeleton, found {len(skeletons)}"
        )
    return skeletons[0]


def is_deepmimic_character(path: Path) -> bool:
    """Whether a ``.txt`` file is a DeepMimic character (a JSON object with a
    ``Skeleton``), not a motion. Only its opening is read: a character names its
    skeleton first."""
    try:
        with path.open("rb") as handle:
            opening = handle.read(CHARACTER_OPENING)
    except OSError:
        return False
    return opening.lstrip()[:1] == b"{" and b'"Skeleton"' in opening


def paired_character(motion: Path) -> Path:
    """The character of a DeepMimic motion file: the one character file in its folder."""
    characters = sorted(
        p
        for p in motion.parent.glob("*")
        if p.suffix.lower() == DEEPMIMIC_SUFFIX and is_deepmimic_character(p)
    )
    if len(characters) != 1:
        raise ValueError(
            f"{motion.name}: its folder must hold exactly one DeepMimic character, "
            f"found {len(characters)}"
        )
    return characters[0]


def _paired_file(path: Path) -> Path | None:
    """The file a clip is read with: an AMC file's skeleton, a DeepMimic motion's
    character; None for a BVH file or where there is none."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".amc":
            return paired_asf(path)
        if suffix == DEEPMIMIC_SUFFIX:
            return paired_character(path)
    except ValueError:
        return None
    return None


def _fingerprint(path: Path) -> list[int]:
    """Size and modification time of a clip's file (and of the file it is read with)."""
    stat = path.stat()
    out = [stat.st_size, stat.st_mtime_ns]
    paired = _paired_file(path)
    if paired is not None:
        other = paired.stat()
        out += [other.st_size, other.st_mtime_ns]
    return out


def load_deepmimic(path: Path) -> CorrectedClip:
    """A DeepMimic motion on the character of its folder, in metres at its file's frame
    time, its joints' half-turn flips undone."""
    motion = read_deepmimic(path, paired_character(path))
    repaired, flips = _without_flips(motion)
    return CorrectedClip(
        repaired, DEEPMIMIC_CONVENTION, flips, motion.num_frames, motion.frame_time
    )


def load_amc(
    path: Path, clip_id: str, asf: Path | None = None, fps: float | None = None
) -> CorrectedClip:
    """An AMC clip on its ASF skeleton (the folder's, unless given) at ``fps``, else the
    known rate of the clip (:data:`AMC_RATE_CORRECTIONS`), else CMU's 120, in SI units,
    its joints' half-turn flips undone."""
    correction = AMC_RATE_CORRECTIONS.get(clip_id)
    if fps is not None:
        note = f"frame rate {fps:g} fps, as given"
    elif correction is not None:
        fps, note = correction.fps, f"frame rate set to {correction.fps:g} fps: {correction.reason}"
    else:
        fps, note = AMC_FPS, f"AMC files carry no frame rate: CMU's {AMC_FPS:g} fps assumed"
    raw = read_asf_amc(asf if asf is not None else paired_asf(path), path, fps)
    motion, flips = _without_flips(raw)
    return CorrectedClip(motion, AMC_CONVENTION, (note, *flips), raw.num_frames, raw.frame_time)


def _without_flips(motion: Motion) -> tuple[Motion, tuple[str, ...]]:
    """The motion with its joints' half-turn flips undone
    (:func:`~solver.preprocess.continue_half_turns`), and a note per flip."""
    repaired, flips = continue_half_turns(motion)
    notes = tuple(
        f"{f.joint} flipped by {math.degrees(f.angle):.0f} deg at frame {f.frame}: "
        "turned back from there on"
        for f in flips
    )
    return repaired, notes


def load_corrected(
    path: Path, clip_id: str, length_units: Mapping[str, float] | None = None
) -> CorrectedClip:
    """Read a BVH (or AMC, :func:`load_amc`, or DeepMimic, :func:`load_deepmimic`) file
    and apply what is known of its convention and clip id: SI lengths, T-pose frame and
    the frames blended in from it dropped, known frame-rate errors fixed, joints'
    half-turn flips undone."""
    if path.suffix.lower() == ".amc":
        return load_amc(path, clip_id)
    if path.suffix.lower() == DEEPMIMIC_SUFFIX:
        return load_deepmimic(path)
    raw = read_bvh(path)
    convention = find_convention(raw.skeleton)
    notes: list[str] = []
    if convention is not None:
        unit = (length_units or {}).get(convention.name, convention.length_unit)
    else:
        unit = estimate_length_unit(raw.skeleton)
        notes.append(f"unknown skeleton: length unit {unit:.5g} m estimated from its rest height")
    motion = raw.with_length_unit(unit)
    if convention is not None and convention.tpose_first_frame and motion.num_frames > 1:
        motion = motion.slice_frames(1)
    blend = 0 if convention is None else convention.blend_in_frames
    if blend and motion.num_frames > blend + 2:
        motion = motion.slice_frames(blend)
        notes.append(f"first {blend} frames after the T-pose dropped: blended in from it")
    correction = CLIP_CORRECTIONS.get(clip_id)
    if correction is not None:
        motion = motion.replace(frame_time=1.0 / correction.fps)
        notes.append(f"frame rate set to {correction.fps:g} fps: {correction.reason}")
    motion, flips = _without_flips(motion)
    notes.extend(flips)
    return CorrectedClip(motion, convention, tuple(notes), raw.num_frames, raw.frame_time)


def make_record(
    path: Path,
    rel: str,
    clip_id: str,
    length_units: Mapping[str, float] | None = None,
    clip: CorrectedClip | None = None,
) -> ClipRecord:
    """Index entry of one BVH or AMC file (behaviour left empty for the database to
    fill); ``clip``: the file already read (an AMC file on a skeleton given apart)."""
    clip = clip if clip is not None else load_corrected(path, clip_id, length_units)
    motion = clip.motion
    phases = tuple(contact_phases(motion)) if motion.num_frames >= 3 else ()
    return ClipRecord(
        id=clip_id,
        path=rel,
        behavior="",
        convention=clip.convention.name if clip.convention else "unknown",
        joints=motion.skeleton.num_joints,
        frames=motion.num_frames,
        fps=motion.fps,
        duration=motion.duration,
        header_frames=clip.header_frames,
        header_frame_time=clip.header_frame_time,
        length_unit=motion.skeleton.length_unit,
        tpose_dropped=clip.header_frames != motion.num_frames,
        skeleton_signature=motion.skeleton.signature,
        corrections=clip.notes,
        contacts=phases,
    )


def _clip_ids(files: Iterable[str]) -> dict[str, str]:
    """Clip id of each file: its stem, or ``folder/stem`` where stems collide. A BVH or
    AMC file keeps its stem where it collides only with DeepMimic files, which become
    ``stem-deepmimic``: the retargets of 13_11 and 13_13 are ``13_11-deepmimic`` and
    ``13_13-deepmimic``, and the BVH clips' ids stay what specs name (and no id of the
    database's gets a slash, which URLs of clips could not carry)."""
    files = list(files)

    def deepmimic(rel: str) -> bool:
        return PurePosixPath(rel).suffix.lower() == DEEPMIMIC_SUFFIX

    counts: dict[tuple[str, bool], int] = {}
    for rel in files:
        key = (PurePosixPath(rel).stem, deepmimic(rel))
        counts[key] = counts.get(key, 0) + 1

    def clip_id(rel: str) -> str:
        stem = PurePosixPath(rel).stem
        same, other = counts[(stem, deepmimic(rel))], counts.get((stem, not deepmimic(rel)), 0)
        if same > 1:
            return rel.rsplit(".", 1)[0]
        if other and deepmimic(rel):
            return f"{stem}{DEEPMIMIC_ID_SUFFIX}"
        return stem

    return {rel: clip_id(rel) for rel in files}
