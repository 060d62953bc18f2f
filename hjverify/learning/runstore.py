"""Finished runs of an experiment kept on disk, so that a long protocol (the seed's 1,000 episodes × 10 seeds ×
every configuration is many hours on a small machine) survives an interruption and continues where it stopped.

``hjverify experiment … --out F`` saves each training run, as soon as it and its evaluation finish, to
``F/runs/<config>-seed<k>.json.gz`` (gzip-compressed JSON, an atomic write: an interrupted run leaves no file). The same command again
trains only the runs whose file is missing; a file is reused only when its *key* — the run-file format, the
hjverify version, the fingerprint of the code that makes a run (:func:`hjverify.learning.runs.code_fingerprint`:
the trainer's and the evaluation's modules), the system's description (code fingerprint and parameters), the configuration's full
:class:`~hjverify.agent.config.TrainConfig`, the evaluation's rollouts, sample size and nominal policy — equals the
new run's, field for field. A file made with other settings is an error that names the first field that differs
(nothing is overwritten). ``--partial`` writes the report from the runs already there, training none; it
accepts runs made by other code (another hjverify version or commit) when every setting matches, and the report
names the code that made them.
"""

from __future__ import annotations

import gzip
import json
import time
import zlib
from pathlib import Path

from .. import __version__
from .._json import dumps, loads_untrusted
from ..errors import InputError
from ..safeio import atomic_path

RUNS_FORMAT = 1  #: version of the run files' layout
MAX_BYTES = 1 << 30  #: most bytes a run file may decompress to (1,000 episodes of CartPole: about 0.5 MB)


def run_key(system, name: str, cfg: dict, rollouts: int, eval_samples: int, nominal) -> dict:
    """What identifies one run and its evaluation (JSON-ready; compared field for field)."""
    from .runs import code_fingerprint

    return json.loads(dumps({"format": RUNS_FORMAT, "hjverify": __version__, "code": code_fingerprint(),
                             "system": system.describe(),
                             "config_name": name, "config": cfg, "rollouts": int(rollouts),
                             "eval_samples": int(eval_samples), "nominal": list(nominal) if nominal else None}))


def _first_difference(old, new, where: str = "") -> str | None:
    """The path of the first field where two JSON values differ, with both values (shortened)."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in list(old) + [k for k in new if k not in old]:
            if k not in old or k not in new:
                return f"{where}{k} ({'absent' if k not in old else 'present'} in the file)"
            d = _first_difference(old[k], new[k], f"{where}{k}.")
            if d:
                return d
        return None
    if old != new:
        return f"{where.rstrip('.')} ({str(old)[:40]} in the file, {str(new)[:40]} now)"
    return None


#: key fields a report of saved runs (``--partial``) does not require to match: the code that made them, which
#: the report names instead (every other field, the settings, must match)
MADE_BY = ("hjverify", "code")


class RunStore:
    """The run files of one experiment folder (``<out>/runs``). ``made_by[path]``: ``{"hjverify", "code"}`` of
    every run loaded or saved."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.made_by: dict[str, dict] = {}

    def path(self, key: dict) -> Path:
        return self.folder / f"{key['config_name']}-seed{int(key['config']['seed'])}.json.gz"

    def load(self, key: dict, any_code: bool = False) -> list[dict] | None:
        """The saved results of the run ``key`` describes; None when it has no file yet. A file that cannot be
        read, or was made with other settings, raises a one-line :class:`InputError`; with ``any_code`` (a
        report of saved runs, nothing trained) a file made by other code (:data:`MADE_BY`) is accepted and its
        code recorded in :attr:`made_by`."""
        p = self.path(key)
        if not p.is_file():
            return None
        try:
            with gzip.open(p, "rb") as f:
                raw = f.read(MAX_BYTES + 1)
            if len(raw) > MAX_BYTES:
                raise ValueError(f"more than {MAX_BYTES} bytes uncompressed")
            data = loads_untrusted(raw)
            old, results = data["key"], data["results"]
            if not isinstance(results, list) or not all(isinstance(r, dict) for r in results):
                raise ValueError("results is not a list of runs")
        except (OSError, EOFError, zlib.error, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{str(p)!r} is not a run file this version can read ({exc}); remove it to train "
                             "that run again", param="out") from None
        if not isinstance(old, dict):
            raise InputError(f"{str(p)!r} is not a run file this version can read (its key is not an object); "
                             "remove it to train that run again", param="out")
        ignore = MADE_BY if any_code else ()
        diff = _first_difference({k: v for k, v in old.items() if k not in ignore},
                                 {k: v for k, v in key.items() if k not in ignore})
        if diff:
            hint = (" (reporting them with this code: --partial)" if diff.split(" ")[0] in MADE_BY else "")
            raise InputError(f"{str(p)!r} was made with other settings ({diff}){hint}; choose another --out, or "
                             "remove the file to train that run again", param="out")
        self.made_by[str(p)] = {k: old.get(k) for k in MADE_BY}
        return results

    def save(self, key: dict, results: list[dict]) -> list[dict]:
        """Write one run's results atomically; returns them as read back (plain JSON), what a later resume
        would load."""
        text = dumps({"key": key, "saved": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                      "results": results}, separators=(",", ":"))
        with atomic_path(self.path(key)) as tmp:
            tmp.write_bytes(gzip.compress(text.encode(), mtime=0))
        self.made_by[str(self.path(key))] = {k: key[k] for k in MADE_BY}
        return json.loads(text)["results"]

    def finished(self) -> list[Path]:
        return sorted(self.folder.glob("*-seed*.json.gz")) if self.folder.is_dir() else []


__all__ = ["MADE_BY", "RUNS_FORMAT", "RunStore", "run_key"]
