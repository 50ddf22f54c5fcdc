"""Stage results keyed by a content hash of their inputs: recompute only what changed.

Each stage of ``brainmesh run`` (and of the Slicer review loop) declares its input files,
its options and its output files. Its key is the SHA-256 of the stage name, the code
version, the options and the *contents* of the input files. The stage is reused when the
key matches the record in ``<out>/.brainmesh/stages.json`` and every recorded output still
exists with the recorded content hash; otherwise it runs and its record is replaced. Because
keys hash contents, a stage whose upstream re-ran but wrote identical bytes is reused.
"""

import hashlib
import json
from pathlib import Path
from typing import Callable, Dict, Iterable, List, Optional

from BrainMeshLib import __version__
from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.run_paths import NAMES

#: the stage records, relative to the results folder
RECORD = Path(NAMES.stage_record)


def file_digest(path: Path, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (a folder: of its files' names and bytes, sorted)."""
    h = hashlib.sha256()
    path = Path(path)
    if path.is_dir():
        for p in sorted(q for q in path.rglob("*") if q.is_file()):
            h.update(str(p.relative_to(path)).encode())
            h.update(file_digest(p).encode())
        return h.hexdigest()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


class StageCache:
    """The record of which stage ran with which key and produced which files."""

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / RECORD
        try:
            self.records: Dict[str, dict] = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            self.records = {}
        self.log: List[tuple] = []   # (stage, "ran" | "reused")

    def key(self, stage: str, inputs: Iterable[Optional[Path]], options: Optional[dict] = None) -> str:
        h = hashlib.sha256()
        h.update(f"{stage}\0{__version__}\0".encode())
        h.update(json.dumps(options or {}, sort_keys=True, default=str).encode())
        for p in inputs:
            h.update(b"\0")
            h.update(file_digest(Path(p)).encode() if p is not None else b"-")
        return h.hexdigest()

    def fresh(self, stage: str, key: str) -> bool:
        rec = self.records.get(stage)
        if not rec or rec.get("key") != key:
            return False
        for rel, digest in rec.get("outputs", {}).items():
            p = self.out_dir / rel
            if not p.exists() or file_digest(p) != digest:
                return False
        return True

    def record(self, stage: str, key: str, outputs: Iterable[Path]) -> None:
        outs = {}
        for p in outputs:
            p = Path(p)
            if p.exists():
                outs[str(p.relative_to(self.out_dir))] = file_digest(p)
        self.records[stage] = {"key": key, "outputs": outs}
        write_text(self.path, json.dumps(self.records, indent=1, sort_keys=True) + "\n")

    def adopt(self, stage: str, outputs: Iterable[Path]) -> None:
        """Make *outputs* (a reviewer's edit of them) the stage's recorded result under its last key.

        A later run with unchanged inputs then reuses the edited result instead of recomputing
        it; a stage never run before gets an empty key, so a real run replaces it.
        """
        rec = self.records.get(stage, {})
        previous = {self.out_dir / rel for rel in rec.get("outputs", {})}
        self.record(stage, rec.get("key", ""), sorted(previous | {Path(p) for p in outputs}, key=str))

    def run(self, stage: str, inputs: Iterable[Optional[Path]], options: Optional[dict],
            compute: Callable[[], Iterable[Path]]) -> bool:
        """Run *compute* (which returns its output paths) unless the stage is fresh.

        Returns True when it ran, False when the recorded result was reused.
        """
        inputs = list(inputs)
        key = self.key(stage, inputs, options)
        if self.fresh(stage, key):
            self.log.append((stage, "reused"))
            return False
        outputs = list(compute())
        self.record(stage, key, outputs)
        self.log.append((stage, "ran"))
        return True
