"""Evaluating a checked ONNX critic: the function the audit measures is the function a filter deploys.

:class:`OnnxFunction` wraps one onnxruntime session over a graph that passed :func:`.onnx_gate.check_graph`:

* **Shapes checked at run time.** Before the first evaluation, every intermediate tensor is computed on batches of
  1 and 2 rows and its shape compared with what inference said (the bounds rest on it); any difference refuses.
* **Batched only where proven.** When the gate proved rows independent, batches are evaluated whole, and each
  batch is spot-checked: a few rows drawn at random (from the operating system's entropy, so a graph cannot know
  them in advance) are evaluated alone and as a reversed batch, and must give the batch's bits exactly (no
  tolerance: a file could scale its outputs until any difference fit one; vectorised kernels that round a row
  differently in a batch only cost speed). Otherwise — or at the first spot-check that differs — rows are evaluated one at a time, which is exactly how a filter deploys a
  critic (``SafetyFilter`` calls it with one row); :attr:`OnnxFunction.mode` says which, and why.
* **No optimisation at load.** Sessions run the graph as written (``ORT_DISABLE_ALL``): constant folding would
  evaluate a file's constant subgraphs inside the session's constructor, where nothing can stop it.
* **Stoppable.** A batch runs in a worker thread; the caller waits in short slices, so an interrupt
  (Ctrl-C, SIGTERM) or a batch past :data:`MAX_BATCH_SECONDS` stops it at once (``RunOptions.terminate``).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..errors import CriticError
from ..safeio import check_interrupt
from .onnx_gate import GraphFacts

MAX_BATCH_SECONDS = 60.0  #: a batch is chosen for about a second of arithmetic; one past this is stopped
TARGET_BATCH_SECONDS = 1.0  #: batches are cut to about this much measured time (interrupts land between them)
PROBE_ROWS = 8  #: the first batch: its time per row sizes the next ones
INLINE_FLOPS = 1 << 22  #: smaller evaluations run in the caller's thread (a thread costs more than they do)
SPOT_ROWS = 16  #: rows per batch checked alone and reversed
ROW_CHUNK = 2048  #: rows evaluated one at a time per worker call (interrupts are checked between rows)


class OnnxFunction:
    """``fn(x)``: float32 ``[n, d]`` → float64 ``[n, A]`` through onnxruntime, as described in the module doc."""

    def __init__(self, path, model, facts: GraphFacts):
        self.path, self.facts = str(path), facts
        self._ort = _onnxruntime()
        self.session = self._session(model.SerializeToString())
        self.name = self.session.get_inputs()[0].name
        self.rows_why = facts.rows_why
        self._row_seconds = None  #: the slowest measured seconds per row of a batch so far
        self._check_shapes(model)

    @property
    def mode(self) -> str:
        """How rows are evaluated, in words (the report cites it)."""
        if not self.rows_why:
            return "batched (rows proven independent; each batch spot-checked)"
        return f"one row at a time, as deployed ({self.rows_why})"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float32)
        if self.rows_why or len(x) < 2:
            return self._rows(x)
        outs, i = [], 0
        while i < len(x):
            # batches of about a second of the time rows were measured to take (an operator that costs more than
            # the gate's model says only makes the batches smaller, never a long one)
            n = len(x) - i if self._row_seconds is None else max(2, int(TARGET_BATCH_SECONDS / self._row_seconds))
            if self._row_seconds is None:
                n = min(n, PROBE_ROWS)
            part = x[i: i + n]
            t0 = time.perf_counter()
            out = self._stoppable(lambda opts, stop, part=part: self._run(part, opts), len(part))
            self._row_seconds = max(self._row_seconds or 0.0, (time.perf_counter() - t0) / len(part), 1e-9)
            bad = self._spot_check(part, out)
            if bad:
                self.rows_why = bad
                return np.concatenate([*outs, self._rows(x[i:])]) if outs else self._rows(x)
            outs.append(out)
            i += len(part)
        return np.concatenate(outs)

    # --------------------------------------------------------------------------------------------------
    def _session(self, blob: bytes, outputs=None):
        opts = self._ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        # no graph optimisation: constant folding would run a file's constant subgraphs at load, unstoppably
        opts.graph_optimization_level = self._ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        opts.log_severity_level = 4  # errors reach the user as hjverify's one line, not onnxruntime's log
        try:
            return self._ort.InferenceSession(blob, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise CriticError(f"{self.path}: onnxruntime refused the graph ({_first_line(exc)})",
                              param="model") from None

    def _run(self, x, opts, session=None, outputs=None):
        return (session or self.session).run(outputs, {self.name: x}, opts)[0 if outputs is None else slice(None)]

    def _rows(self, x: np.ndarray) -> np.ndarray:
        """One row at a time (the deployed function), in stoppable chunks."""
        outs = []
        for i in range(0, len(x), ROW_CHUNK):
            chunk = x[i: i + ROW_CHUNK]

            def work(opts, stop, chunk=chunk):
                rows = []
                for r in range(len(chunk)):
                    if stop.is_set():
                        return None
                    rows.append(self._run(chunk[r: r + 1], opts))
                return np.concatenate(rows) if rows else np.zeros((0, self.facts.n_out))
            outs.append(self._stoppable(work, len(chunk)))
        return np.concatenate(outs) if outs else np.zeros((0, self.facts.n_out))

    def _spot_check(self, x, out) -> str:
        """A few random rows alone and as a reversed batch must give the batch's bits exactly (a tolerance would
        let a file scale its outputs until any difference fits); the reason if not."""
        rng = np.random.default_rng()  # fresh entropy: a graph cannot tell in advance which rows are checked
        idx = rng.choice(len(x), size=min(SPOT_ROWS, len(x)), replace=False)
        alone = np.concatenate([self._run(x[i: i + 1], self._ort.RunOptions()) for i in idx])
        reverse = self._run(np.ascontiguousarray(x[idx[::-1]]), self._ort.RunOptions())[::-1]
        ref = np.asarray(out[idx], np.float64)
        for got, how in ((alone, "alone"), (reverse, "in another batch")):
            got = np.asarray(got, np.float64)
            same = got == ref
            if not np.all(same | (np.isnan(got) & np.isnan(ref))):
                diff = float(np.nanmax(np.abs(got - ref)))
                return f"rows evaluated {how} differed from the batch by up to {diff:.3g}"
        return ""

    def _stoppable(self, work, n: int):
        """Run ``work(run_options, stop_event)`` so that an interrupt or an overrun stops it within a batch."""
        opts, stop = self._ort.RunOptions(), threading.Event()
        if self.facts.row_flops * n <= INLINE_FLOPS:
            return work(opts, stop)
        box: dict = {}

        def target():
            try:
                box["out"] = work(opts, stop)
            except Exception as exc:  # whatever onnxruntime raises, re-raised in the caller
                box["err"] = exc
        t = threading.Thread(target=target, name="hjverify-critic", daemon=True)
        t0 = time.monotonic()
        t.start()
        try:
            while t.is_alive():
                t.join(0.02)
                check_interrupt()
                if t.is_alive() and time.monotonic() - t0 > MAX_BATCH_SECONDS:
                    raise CriticError(f"{self.path}: the critic took more than {MAX_BATCH_SECONDS:.0f} s on "
                                      f"{n} states, far beyond what its graph's size promises; stopped",
                                      param="model")
        except BaseException:
            opts.terminate = True
            stop.set()
            t.join()
            raise
        if "err" in box:
            raise box["err"]
        return box["out"]

    def _check_shapes(self, model) -> None:
        """Every intermediate's real shape on 1 and 2 rows must be the inferred one with N substituted."""
        import onnx

        facts = self.facts
        names = [o for o in facts.intermediates if o in facts.shapes]
        probe = onnx.ModelProto()
        probe.CopyFrom(model)
        del probe.graph.value_info[:]
        for name in names:
            probe.graph.output.append(onnx.helper.make_tensor_value_info(name, facts.types[name], None))
        session = self._session(probe.SerializeToString())
        every = [facts.output, *names]
        d = facts.shapes[self.name][1]
        for n in (1, 2):
            try:
                got = self._stoppable(lambda opts, stop, n=n: self._run(np.zeros((n, d), np.float32), opts,
                                                                        session, every), n)
            except CriticError:
                raise
            except Exception as exc:
                raise CriticError(f"{self.path}: the critic failed on {n} zero state(s) ({_first_line(exc)})",
                                  param="model") from None
            for name, arr in zip(every, got):
                want = tuple(n if x is None else x for x in facts.shapes[name])
                if tuple(np.shape(arr)) != want:
                    raise CriticError(f"{self.path}: ONNX model refused: tensor {name!r} has shape "
                                      f"{tuple(np.shape(arr))} on {n} row(s), not the {want} inference gives",
                                      param="model")


def _onnxruntime():
    try:
        import onnxruntime as ort
    except ImportError:  # pragma: no cover - a dependency
        raise CriticError("reading ONNX critics needs the onnxruntime package") from None
    return ort


def _first_line(exc) -> str:
    return next((ln for ln in str(exc).splitlines() if ln.strip()), type(exc).__name__)[:160]


__all__ = ["MAX_BATCH_SECONDS", "OnnxFunction"]
