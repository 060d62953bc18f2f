"""Finished runs of an experiment kept on disk, so that a long protocol (the seed's 1,000 episodes × 10 seeds ×
every configuration is many hours on a small machine) survives an interruption and continues where it stopped.

``hjverify experiment … --out F`` saves each training run, as soon as it and its evaluation finish, to
``F/runs/<config>-seed<k>.json.gz`` (gzip-compressed: one line of JSON with the run's key, one with its results;
an atomic write, which a Ctrl-C or SIGTERM arriving meanwhile does not stop, so a finished run is never lost and
an interrupted one leaves no file). The same command again trains only the runs whose file is missing; a file is
reused only when its *key* equals the new run's, field for field: the run-file format, the fingerprint of the code
that makes a run (:func:`hjverify.learning.runs.code_fingerprint`), the library versions, the system's
description (code fingerprint and parameters), the configuration's full
:class:`~hjverify.agent.config.TrainConfig`, the trainer (and for the compiled one its mapping, backend and the
seeds trained in one program), and the evaluation's rollouts, sample size and nominal policy. A file made with
other settings is an error that names the first field that differs (nothing is overwritten). ``--partial``
writes the report from the runs already there, training none; it accepts runs made by other code or library
versions (:data:`MADE_BY`) when every setting matches, and the report names what made each configuration's runs.

A key guards against accidents, not against forgery: anyone can write a file with a matching key, and a run's
numbers are not re-derived when it is loaded (that would be training it again). A runs folder from someone else
is their claim, not evidence; the files are checked for the structure the report reads, so a damaged or hostile
one is a one-line error, not a traceback or a number in the wrong place.
"""

from __future__ import annotations

import gzip
import json
import math
import zlib
from numbers import Real
from pathlib import Path

from .._json import dumps, loads_untrusted
from ..errors import InputError
from ..io.artifact import library_versions
from ..safeio import atomic_path

RUNS_FORMAT = 2  #: version of the run files' layout (2: key line, results line; code and libraries in the key)
MAX_BYTES = 16 << 20  #: most bytes a run file may decompress to (1,000 CartPole episodes with 4 exploring
#: episodes each: about 2 MB)

#: key fields that say what made a run rather than what was asked of it: a report of saved runs (``--partial``)
#: accepts other values and names them; every other field must match
MADE_BY = ("code", "libraries")

#: configuration fields added after run files were first written, with the value that does what the code did
#: before the field existed: a file without one ran that way (:func:`with_later_fields`)
LATER_FIELDS = {"explore_nominal": "policy"}


def with_later_fields(config):
    """A saved run's configuration with every :data:`LATER_FIELDS` entry it lacks (anything else unchanged)."""
    if not isinstance(config, dict):
        return config
    return {**config, **{k: v for k, v in LATER_FIELDS.items() if k not in config}}  # the file's order kept


def run_key(system, name: str, cfg: dict, rollouts: int, eval_samples: int, nominal, trainer: dict) -> dict:
    """What identifies one run and its evaluation (JSON-ready; compared field for field). ``trainer``:
    ``{"name": "numpy"}`` or the compiled trainer's ``{"name": "jax", "mapping", "backend", "program_seeds"}``."""
    from .runs import code_fingerprint

    return json.loads(dumps({"format": RUNS_FORMAT, "code": code_fingerprint(), "libraries": library_versions(),
                             "system": system.describe(), "config_name": name, "config": cfg,
                             "trainer": trainer, "rollouts": int(rollouts), "eval_samples": int(eval_samples),
                             "nominal": list(nominal) if nominal else None}))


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


def _number(x, what: str) -> None:
    if isinstance(x, bool) or not isinstance(x, Real) or not math.isfinite(x):
        raise ValueError(f"{what} is not a number")


def _fields(obj, fields: dict, what: str) -> None:
    """``obj`` is a dict holding each of ``fields`` (name: ``"number"``, ``"bool"``, ``"str"``, ``"list"``,
    ``"dict"``, a nested dict of fields, or a tuple of those meaning "or")."""
    if not isinstance(obj, dict):
        raise ValueError(f"{what} is not an object")
    for k, kind in fields.items():
        if k not in obj:
            raise ValueError(f"{what} has no {k!r}")
        v, where = obj[k], f"{what}.{k}"
        kinds = kind if isinstance(kind, tuple) else (kind,)
        errors = []
        for kd in kinds:
            try:
                if isinstance(kd, dict):
                    _fields(v, kd, where)
                elif kd == "number":
                    _number(v, where)
                elif kd == "none":
                    if v is not None:
                        raise ValueError(f"{where} is not null")
                elif not isinstance(v, {"bool": bool, "str": str, "list": list, "dict": dict}[kd]):
                    raise ValueError(f"{where} is not a {kd}")
                break
            except ValueError as exc:
                errors.append(exc)
        else:
            raise errors[0]


_RATE = {"lower": "number", "upper": "number"}
_EPISODE = {"return": "number", "failed": "bool", "shield_rate": "number"}
_EVALUATION = {"false_safe": _RATE, "false_unsafe": _RATE, "threshold": "number",
               "closed_loop": {"reset": "number", "certified safe": "number"},
               "override_rate": {"reset": "number", "certified safe": "number"}}
_SUMMARY = {"steps_per_second": "number", "gamma_safety_final": "number", "monitor": "list"}
_MONITOR = {"episode": "number", "false_safe": _RATE, "false_unsafe": _RATE}


def check_results(results, key: dict) -> None:
    """Raise ValueError unless ``results`` is what :func:`hjverify.learning.runs._evaluated` returns for the run
    ``key`` describes: one or two evaluations (the deployed threshold, and for the certified + closed-loop rule
    the certified one) of that run's configuration and seed, each with every field the report reads."""
    name = key["config_name"]
    if not isinstance(results, list) or not 1 <= len(results) <= 2:
        raise ValueError("results is not a list of one or two evaluations")
    names = [r.get("name") if isinstance(r, dict) else None for r in results]
    if names not in ([name], [name, f"{name}_certified"]):
        raise ValueError(f"results are named {names}, not {name!r} (and {name + '_certified'!r})")
    for i, r in enumerate(results):
        where = f"results[{i}]"
        _fields(r, {"config": "dict", "log": "list", "summary": _SUMMARY, "evaluation": _EVALUATION}, where)
        r["config"] = with_later_fields(r["config"])
        if r["config"] != key["config"]:
            raise ValueError(f"{where}.config is not the configuration of the key")
        if not r["log"]:
            raise ValueError(f"{where}.log is empty")
        for j, e in enumerate(r["log"]):
            _fields(e, _EPISODE, f"{where}.log[{j}]")
            if "start" in e and not isinstance(e["start"], str):
                raise ValueError(f"{where}.log[{j}].start is not a string")
        for j, m in enumerate(r["summary"]["monitor"]):
            _fields(m, _MONITOR, f"{where}.summary.monitor[{j}]")
        ev = r["evaluation"]
        if "tradeoff" in ev:
            _fields(ev["tradeoff"], {"best": ("none", {"false_unsafe_upper": "number"})}, f"{where}.tradeoff")
        if "nominal" in ev:
            _fields(ev["nominal"], {"policy": "str", "episodes": "number", "failures": "number",
                                    "override_rate": "number", "mean_return": "number"}, f"{where}.nominal")
    reset = [e for e in results[0]["log"] if e.get("start", "reset") == "reset"]
    if len(reset) != key["config"].get("episodes"):
        raise ValueError(f"the log has {len(reset)} training episodes, not the configuration's "
                         f"{key['config'].get('episodes')}")


class RunStore:
    """The run files of one experiment folder (``<out>/runs``). ``made_by[path]``: the :data:`MADE_BY` fields
    of every run loaded or saved."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.made_by: dict[str, dict] = {}

    def path(self, key: dict) -> Path:
        return self.folder / f"{key['config_name']}-seed{int(key['config']['seed'])}.json.gz"

    def _read(self, p: Path) -> tuple[dict, bytes]:
        with gzip.open(p, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
        if len(raw) > MAX_BYTES:
            raise ValueError(f"more than {MAX_BYTES} bytes uncompressed")
        head, _, rest = raw.partition(b"\n")
        old = loads_untrusted(head)
        if not isinstance(old, dict):
            raise ValueError("its key is not an object")
        return old, rest

    def load(self, key: dict, any_code: bool = False) -> list[dict] | None:
        """The saved results of the run ``key`` describes; None when it has no file yet. A file that cannot be
        read, was made with other settings or lacks what the report reads raises a one-line
        :class:`InputError`; with ``any_code`` (a report of saved runs, nothing trained) a file made by other
        code or libraries (:data:`MADE_BY`) is accepted and what made it recorded in :attr:`made_by`."""
        p = self.path(key)
        if not p.exists():
            return None
        if not p.is_file():
            raise InputError(f"{str(p)!r} is not a file; remove it to train that run again", param="out")
        try:
            old, rest = self._read(p)
        except (OSError, EOFError, zlib.error, ValueError) as exc:
            raise InputError(f"{str(p)!r} is not a run file this version can read ({exc}); remove it to train "
                             "that run again", param="out") from None
        if "config" in old:
            old["config"] = with_later_fields(old["config"])
        ignore = MADE_BY if any_code else ()
        diff = _first_difference({k: v for k, v in old.items() if k not in ignore},
                                 {k: v for k, v in key.items() if k not in ignore})
        if diff:
            hint = (" (to report it as it is: --partial)" if diff.split(" ")[0].split(".")[0] in MADE_BY
                    else "")
            raise InputError(f"{str(p)!r} was made with other settings ({diff}){hint}; choose another --out, or "
                             "remove the file to train that run again", param="out")
        try:
            results = loads_untrusted(rest)
            check_results(results, key)
        except ValueError as exc:
            raise InputError(f"{str(p)!r} is not a run file this version can read ({exc}); remove it to train "
                             "that run again", param="out") from None
        self.made_by[str(p)] = {k: old[k] for k in MADE_BY}
        return results

    def save(self, key: dict, results: list[dict]) -> list[dict]:
        """Write one run's results atomically (a signal arriving meanwhile waits for the rename); returns them as
        read back (plain JSON), what a later resume loads."""
        text = (dumps(key, separators=(",", ":")) + "\n"
                + dumps(results, separators=(",", ":")))
        out = json.loads(text.partition("\n")[2])
        check_results(out, key)  # what a resume would refuse is not written
        with atomic_path(self.path(key), interruptible=False) as tmp:
            tmp.write_bytes(gzip.compress(text.encode(), mtime=0))
        self.made_by[str(self.path(key))] = {k: key[k] for k in MADE_BY}
        return out


__all__ = ["LATER_FIELDS", "MADE_BY", "RUNS_FORMAT", "RunStore", "check_results", "run_key", "with_later_fields"]
