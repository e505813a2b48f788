"""The deployed policy: an exported Q-network run by onnxruntime (or numpy).

No torch, no GP. ``Policy.load(path, grid_size=...)`` reads the model,
validates its ``gdm_edge`` metadata against the runtime's grid, and checks the
input signature; ``act(observation, valid_actions)`` returns the best valid
action, ``q_values(states)`` scores a batch.

Session options suit a small board: one intra-op thread by default, full
graph optimisation, sequential execution. If onnxruntime cannot be imported
(or ``backend="numpy"``), the numpy reference executor of
``gdm_edge.onnx_lite`` runs the same file, with a warning.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from gdm_edge.errors import InputFileError, ModelMismatchError, naming
from gdm_edge.meta import ONNX_META_KEY, meta_from_json, validate_meta
from gdm_edge.onnx_lite import NumpyExecutor, content_digest, read_onnx

log = logging.getLogger(__name__)

INPUT_NAME, OUTPUT_NAME = "state", "q_values"
PARITY_KEY = "gdm_edge_parity"
"""ONNX metadata key of gdm-export's parity proof (JSON: states, max_abs_diff, argmax_agreement, tolerance,
and ``sha256``, the ``content_digest`` of the file it proves, checked at every load)."""


def _check_signature(shape: list, elem_ok: bool, grid: int) -> None:
    if not elem_ok:
        raise ModelMismatchError("input dtype", "float32", "another element type")
    if len(shape) != 4:
        raise ModelMismatchError("input rank", 4, len(shape))
    fixed = [d for d in shape[1:]]
    if fixed != [3, grid, grid]:
        raise ModelMismatchError("input shape", ["N", 3, grid, grid], shape)


def _parity(text: str | None) -> dict | None:
    """The stored parity proof; an unreadable one counts as none (it is a record, not a check)."""
    if text is None:
        return None
    try:
        p = json.loads(text)
    except json.JSONDecodeError:
        return None
    return p if isinstance(p, dict) else None


class Policy:
    def __init__(self, path: str | Path, meta: dict, runner, backend: str, parity: dict | None = None,
                 data: bytes | None = None):
        self.path = Path(path)
        self.meta = meta
        self.grid_size = int(meta["grid_size"])
        self.conc_scale = float(meta["conc_scale"])
        self._run = runner
        self.backend = backend
        self.parity = parity
        """gdm-export's parity proof stored in the file (``PARITY_KEY``), or None for a model without one."""
        # The proof is of the file gdm-export wrote: one flipped bit in a weight (a damaged copy to the
        # board) still loads, passes the NaN check below and flies a different policy under the old proof.
        want = (parity or {}).get("sha256")
        if want is not None:
            got = content_digest(self.path.read_bytes() if data is None else data, PARITY_KEY)  # the bytes run
            if got != want:
                raise ModelMismatchError("contents", f"the file gdm-export proved (sha256 {str(want)[:16]}...)",
                                         f"other contents (sha256 {got[:16]}...): changed since its export, "
                                         "a damaged copy or an edit; export it again", self.path)
        # A NaN or inf weight makes every Q-value of a blank state NaN (0 * NaN is NaN): refuse the
        # model here, before a flight arms, rather than at the first decision in the air.
        blank = np.zeros((1, 3, self.grid_size, self.grid_size), np.float32)
        try:
            q = self.q_values(blank)
        except ModelMismatchError as e:
            raise ModelMismatchError("weights", "finite numbers", "NaN or inf (its Q-values are not finite)",
                                     self.path) from e
        except (KeyError, ValueError, IndexError, TypeError) as e:  # the numpy executor on a malformed graph
            raise ModelMismatchError("graph", "one that runs", f"{type(e).__name__}: {str(e)[:120]}",
                                     self.path) from e
        if q.shape != (1, 4):
            raise ModelMismatchError("output shape", ["N", 4], list(q.shape), self.path)

    @classmethod
    def load(cls, path: str | Path, grid_size: int | None = None, threads: int = 1, backend: str = "auto") -> "Policy":
        """Load and validate a model. ``backend``: 'auto' (onnxruntime, else numpy), 'onnxruntime', 'numpy'."""
        path = Path(path)
        with naming(path):  # a mismatch names the file: gdm-fly, gdm-eval, ... may be given one of several models
            return cls._load(path, grid_size, threads, backend)

    @classmethod
    def _load(cls, path: Path, grid_size: int | None, threads: int, backend: str) -> "Policy":
        if not path.is_file():
            raise InputFileError(path, "a directory, not a model file" if path.is_dir() else "model file not found")
        with path.open("rb") as f:
            if f.read(4) == b"PK\x03\x04":  # a zip: torch.save's format (an ONNX ModelProto opens with 0x08)
                raise InputFileError(path, "a torch checkpoint, not an ONNX model: export it first "
                                           f"(gdm-export {path} -o MODEL.onnx)")
        if backend not in ("auto", "onnxruntime", "numpy"):
            raise ValueError(f"unknown backend {backend!r}")
        ort = None
        if backend in ("auto", "onnxruntime"):
            try:
                import onnxruntime as ort  # noqa: F811
            except ImportError:
                if backend == "onnxruntime":
                    raise
                log.warning("onnxruntime is not importable; using the numpy reference executor (slower)")
        if ort is not None:
            return cls._load_ort(path, grid_size, threads, ort)
        data = path.read_bytes()
        graph = read_onnx(path, data)
        meta = cls._meta(path, graph.metadata.get(ONNX_META_KEY), grid_size)
        name, elem, shape = graph.inputs[0]
        if name != INPUT_NAME:
            raise ModelMismatchError("input name", INPUT_NAME, name)
        _check_signature(shape, elem == 1, int(meta["grid_size"]))
        try:
            ex = NumpyExecutor(graph)
        except NotImplementedError as e:
            raise ModelMismatchError("graph", "Conv/Relu/Flatten/Gemm for the numpy executor", str(e)) from e
        return cls(path, meta, ex.run, "numpy", _parity(graph.metadata.get(PARITY_KEY)), data)

    @staticmethod
    def _meta(path: Path, text: str | None, grid_size: int | None) -> dict:
        if text is None:
            raise ModelMismatchError(f"metadata key '{ONNX_META_KEY}'", "present", "missing")
        return validate_meta(meta_from_json(text), grid_size)

    @classmethod
    def _load_ort(cls, path: Path, grid_size: int | None, threads: int, ort) -> "Policy":
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        data = path.read_bytes()  # one read: the bytes checked against the proof are the ones run
        try:
            sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf types
            msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
            raise InputFileError(path, f"not a loadable ONNX model ({msg})") from e
        meta = cls._meta(path, sess.get_modelmeta().custom_metadata_map.get(ONNX_META_KEY), grid_size)
        inp = sess.get_inputs()
        if len(inp) != 1 or inp[0].name != INPUT_NAME:
            raise ModelMismatchError("inputs", [INPUT_NAME], [i.name for i in inp])
        _check_signature(list(inp[0].shape), inp[0].type == "tensor(float)", int(meta["grid_size"]))
        out_name = sess.get_outputs()[0].name

        def run(x: np.ndarray) -> np.ndarray:
            return sess.run([out_name], {INPUT_NAME: x})[0]

        return cls(path, meta, run, "onnxruntime", _parity(sess.get_modelmeta().custom_metadata_map.get(PARITY_KEY)),
                   data)

    # -- inference --------------------------------------------------------
    def q_values(self, states: np.ndarray) -> np.ndarray:
        """Q-values ``[N, 4]`` for float32 states ``[N, 3, l, l]`` (validated: onnxruntime misses some)."""
        states = np.asarray(states)
        if states.dtype != np.float32:
            raise ModelMismatchError("input dtype", "float32", str(states.dtype), self.path)
        l = self.grid_size
        if states.ndim != 4 or states.shape[1:] != (3, l, l):
            raise ModelMismatchError("input shape", f"[N, 3, {l}, {l}]", list(states.shape), self.path)
        if not np.all(np.isfinite(states)):
            raise ModelMismatchError("input values", "finite numbers", "NaN or inf", self.path)
        q = self._run(np.ascontiguousarray(states))
        if not np.all(np.isfinite(q)):  # argmax would pick the first NaN's action, silently
            raise ModelMismatchError("Q-values", "finite numbers", "NaN or inf", self.path)
        return q

    def act_batch(self, states: np.ndarray, valid_actions: np.ndarray | None = None) -> np.ndarray:
        """Best action per state; invalid actions (False in ``valid_actions [N, 4]``) are never chosen
        while a valid one exists."""
        q = self.q_values(states)
        if valid_actions is not None:
            valid = np.asarray(valid_actions, dtype=bool).reshape(q.shape)
            q = np.where(valid | ~valid.any(axis=1, keepdims=True), q, -np.inf)
        return np.argmax(q, axis=1)

    def act(self, observation: np.ndarray, valid_actions: np.ndarray | None = None) -> int:
        """One decision for one observation ``[3, l, l]``."""
        obs = np.asarray(observation)
        if obs.ndim != 3:
            raise ModelMismatchError("observation rank", 3, obs.ndim, self.path)
        va = None if valid_actions is None else np.asarray(valid_actions, dtype=bool).reshape(1, 4)
        return int(self.act_batch(obs[None], va)[0])
