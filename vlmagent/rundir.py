"""The run folder's layout, known here only: every other module asks a :class:`RunDir`.

A training run (``vlmagent train``)::

    RUN/
      config.json          env, agent description, PPO settings, provenance
      metrics.jsonl        one line per PPO update
      eval.jsonl           one line per periodic evaluation (--eval-every)
      heldout.json         the final policy against the starting one (closing report)
      probe.json           the starting policy on the probe states (:mod:`vlmagent.ppo.probe`)
      tensorboard/         with --tensorboard
      .lock                held by the one process that writes the run
      checkpoints/step-N/  periodic checkpoints (:mod:`vlmagent.checkpoint`)
      final/               the final checkpoint

An evaluation (``zeroshot``, ``eval``) writes one ``result.json`` into its folder. A
checkpoint folder's own files (``vlmagent.json``, the weights, ``trainer_state.pt``) are
:mod:`vlmagent.checkpoint`'s.
"""

from __future__ import annotations

import re
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from vlmagent.checkpoint import Checkpoint, is_checkpoint, is_leftover, load_checkpoint
from vlmagent.errors import VlmAgentError

CONFIG = "config.json"
METRICS = "metrics.jsonl"
EVALS = "eval.jsonl"
HELDOUT = "heldout.json"
PROBE = "probe.json"
RESULT = "result.json"
#: The episode viewer's page of a result's recorded episodes, beside its result.json
#: (``compare --env ... --record N``; ``compare --html`` links it).
EPISODES_PAGE = "episodes.html"
"""The one file of an evaluation folder (``zeroshot``, ``eval``)."""
_TENSORBOARD = "tensorboard"
_LOCK = ".lock"
_CHECKPOINTS = "checkpoints"
_FINAL = "final"
_STEP = re.compile(r"^step-(\d+)$")


@dataclass(frozen=True)
class RunDir:
    """A training run's folder (which need not exist yet)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def __str__(self) -> str:
        return str(self.root)

    # ------------------------------------------------------------------ files
    @property
    def config(self) -> Path:
        return self.root / CONFIG

    @property
    def metrics(self) -> Path:
        return self.root / METRICS

    @property
    def evals(self) -> Path:
        return self.root / EVALS

    @property
    def heldout(self) -> Path:
        return self.root / HELDOUT

    @property
    def probe(self) -> Path:
        return self.root / PROBE

    @property
    def tensorboard(self) -> Path:
        return self.root / _TENSORBOARD

    @property
    def lock(self) -> Path:
        return self.root / _LOCK

    # ------------------------------------------------------------ checkpoints
    @property
    def final(self) -> Path:
        return self.root / _FINAL

    def step(self, global_step: int) -> Path:
        """The periodic checkpoint written at ``global_step``."""
        return self.root / _CHECKPOINTS / f"step-{global_step}"

    def steps(self) -> list[Path]:
        """The ``step-N`` checkpoint folders (complete or not), by increasing N."""
        folder = self.root / _CHECKPOINTS
        if not folder.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in folder.iterdir()
                 if (m := _STEP.match(p.name)) and p.is_dir()]
        return [p for _n, p in sorted(found)]

    @property
    def is_run(self) -> bool:
        """The folder holds a training run (its ``config.json``)."""
        return self.config.is_file()

    @property
    def has_final(self) -> bool:
        return is_checkpoint(self.final)

    @property
    def has_checkpoint(self) -> bool:
        """At least one complete checkpoint (``final/`` or a ``step-N/``)."""
        return self.has_final or any(is_checkpoint(p) for p in self.steps())

    def latest(self) -> Checkpoint:
        """The resumable checkpoint with the largest global step (``final/`` wins a tie);
        a damaged one is skipped with a warning."""
        candidates = [*self.steps(), *([self.final] if self.has_final else [])]
        best: Checkpoint | None = None
        for path in candidates:
            try:
                ckpt = load_checkpoint(path)
            except VlmAgentError as exc:  # one damaged checkpoint must not block the others
                print(f"warning: skipping damaged checkpoint {path}: {exc}", file=sys.stderr)
                continue
            if ckpt.resumable and (best is None or ckpt.global_step >= best.global_step):
                best = ckpt
        if best is None:
            raise VlmAgentError(
                f"{self.root} has no resumable checkpoint (checkpoints/step-N/ or final/)"
            )
        return best

    def clean_temporaries(self) -> list[Path]:
        """Remove the half-written checkpoint folders a killed process left behind. Call
        it holding the run's lock: then no live writer owns them. Returns what went."""
        removed = []
        for parent in (self.root, self.root / _CHECKPOINTS):
            if not parent.is_dir():
                continue
            for p in parent.iterdir():
                if p.is_dir() and is_leftover(p):
                    shutil.rmtree(p, ignore_errors=True)
                    removed.append(p)
        return removed

    @classmethod
    def of(cls, path: Path) -> RunDir:
        """The run a path names: the run folder itself, or one of its checkpoints
        (``final/``, ``checkpoints/step-N/``)."""
        path = Path(path)
        if is_checkpoint(path) and not (path / CONFIG).is_file():
            if path.name == _FINAL:
                return cls(path.parent)
            if _STEP.match(path.name) and path.parent.name == _CHECKPOINTS:
                return cls(path.parent.parent)
        return cls(path)


def latest_checkpoint(path: Path) -> Checkpoint:
    """``path`` if it is a checkpoint folder, else the latest resumable checkpoint of the
    run folder ``path`` (:meth:`RunDir.latest`)."""
    path = Path(path)
    if is_checkpoint(path):
        return load_checkpoint(path)
    if path.exists() and not path.is_dir():
        raise VlmAgentError(f"{path} is a file, not a run or checkpoint folder")
    if not path.is_dir():
        raise VlmAgentError(f"run directory {path} does not exist")
    return RunDir(path).latest()


def enclosing_checkpoint(path: Path, levels: int = 3) -> Path | None:
    """The checkpoint folder that ``path`` is (or lies up to ``levels`` folders inside),
    if any: a run must not be written into one."""
    path = Path(path)
    for parent in (path, *list(path.parents)[:levels]):
        if is_checkpoint(parent):
            return parent
    return None


def fresh_run_dir(root: Path, stem: str) -> Path:
    """``root/stem``, or ``root/stem-2``, ``-3``, ... : the first one that holds no run."""
    candidate, k = Path(root) / stem, 1
    while (candidate / CONFIG).exists():
        k += 1
        candidate = Path(root) / f"{stem}-{k}"
    return candidate


def has_result(folder: Path) -> bool:
    """An evaluation folder that holds its ``result.json``."""
    return (Path(folder) / RESULT).is_file()
