"""Export a trained policy for deployment: ONNX, and plain numpy arrays with a reference forward pass.

    mjx-safe-sac-export RUN --onnx policy.onnx --npz policy.npz [--checkpoint latest]

Both hold the deterministic policy eval.py measures, ``action = tanh(mean(obs))``: the actor's dense
layers (ReLU between them), the first half of its last layer's outputs, tanh. ``obs`` is the run's
observation (51 numbers by default, 48 with the paper's; docs/task.md), ``action`` the 6 joint increments
in [-1, 1]. The ONNX graph is built from the actor's arrays with ``onnx.helper`` (MatMul, Add, Relu, Slice,
Tanh; a dynamic batch axis); jax2onnx, which would trace the JAX function instead, cannot be installed
beside this package: jax2onnx 0.17.1 requires orbax-checkpoint < 0.11.37 and the package needs 0.12.
``policy.npz`` holds ``w0, b0, w1, b1, ...`` for ``numpy_policy`` (30 lines, no dependency but numpy).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from mjx_safe_sac.cli_options import OneLineParser

ONNX_OPSET = 17
# The IR version the file declares: onnx 1.23 writes 14 by default, which onnxruntime 1.30 cannot read;
# 10 is the oldest that holds opset 17 and what runtimes of the last two years read.
ONNX_IR_VERSION = 10


def actor_arrays(actor_params: Any) -> dict[str, np.ndarray]:
    """The actor's dense layers as ``w0, b0, w1, b1, ...`` (float32, input side first)."""
    layers = actor_params["params"]["MLP_0"]
    names = sorted(layers, key=lambda name: int(name.split("_")[-1]))  # Dense_0, Dense_1, ...
    arrays = {}
    for i, name in enumerate(names):
        arrays[f"w{i}"] = np.asarray(layers[name]["kernel"], np.float32)
        arrays[f"b{i}"] = np.asarray(layers[name]["bias"], np.float32)
    return arrays


def numpy_policy(arrays: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """The reference forward pass: ``obs`` (N, observation size) -> ``action`` (N, 6), what eval.py's
    policy computes."""
    n_layers = len([k for k in arrays if k.startswith("w")])
    x = np.asarray(obs, np.float32)
    for i in range(n_layers):
        x = x @ arrays[f"w{i}"] + arrays[f"b{i}"]
        if i < n_layers - 1:
            x = np.maximum(x, 0.0)
    mean = x[:, : x.shape[1] // 2]  # the last layer gives (mean, log_std); the policy acts on the mean
    return np.tanh(mean)


def onnx_model(arrays: dict[str, np.ndarray]) -> Any:
    """The same forward pass as an ONNX model: input ``obs`` [batch, observation size], output ``action``
    [batch, 6]."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_layers = len([k for k in arrays if k.startswith("w")])
    obs_size, action_size = arrays["w0"].shape[0], arrays[f"w{n_layers - 1}"].shape[1] // 2
    nodes, x = [], "obs"
    for i in range(n_layers):
        nodes.append(helper.make_node("MatMul", [x, f"w{i}"], [f"matmul{i}"]))
        nodes.append(helper.make_node("Add", [f"matmul{i}", f"b{i}"], [f"dense{i}"]))
        x = f"dense{i}"
        if i < n_layers - 1:
            nodes.append(helper.make_node("Relu", [x], [f"relu{i}"]))
            x = f"relu{i}"
    consts = {
        "mean_start": np.array([0], np.int64),
        "mean_end": np.array([action_size], np.int64),
        "mean_axis": np.array([1], np.int64),
    }
    nodes.append(helper.make_node("Slice", [x, "mean_start", "mean_end", "mean_axis"], ["mean"]))
    nodes.append(helper.make_node("Tanh", ["mean"], ["action"]))
    initializers = [numpy_helper.from_array(v, k) for k, v in {**arrays, **consts}.items()]
    graph = helper.make_graph(
        nodes,
        "mjx_safe_sac_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", action_size])],
        initializers,
    )
    model = helper.make_model(
        graph,
        producer_name="mjx_safe_sac",
        opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
        ir_version=ONNX_IR_VERSION,
    )
    onnx.checker.check_model(model)
    return model


def build_parser() -> argparse.ArgumentParser:
    from mjx_safe_sac.evaluation.evaluate import checkpoint_arg

    parser = OneLineParser(
        prog="mjx-safe-sac-export",
        description="Export a run's deterministic policy as ONNX and/or numpy arrays.",
    )
    parser.add_argument("run_dir", type=Path, help="run directory written by train.py")
    parser.add_argument("--onnx", type=Path, default=None, help="write the ONNX model here (needs onnx)")
    parser.add_argument("--npz", type=Path, default=None, help="write the arrays for numpy_policy here")
    parser.add_argument(
        "--checkpoint",
        type=checkpoint_arg,
        default="final",
        help="final (default), best, latest, or a checkpoint's iteration, as eval.py --checkpoint",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.onnx is None and args.npz is None:
        parser.error("give --onnx PATH and/or --npz PATH")
    if args.npz is not None and args.npz.suffix != ".npz":
        parser.error(f"--npz {args.npz}: use a .npz path")
    from mjx_safe_sac.evaluation.evaluate import EvalError, load_run
    from mjx_safe_sac.training.checkpoint import atomic_write_bytes

    try:
        run = load_run(args.run_dir, args.checkpoint)
    except EvalError as exc:
        print(f"mjx-safe-sac-export: error: {exc}", file=sys.stderr)
        return 2
    arrays = actor_arrays(run.params["actor_params"])
    for path in (args.onnx, args.npz):
        if path is not None and not path.parent.is_dir():
            print(f"mjx-safe-sac-export: error: {path}: no such directory {path.parent}", file=sys.stderr)
            return 2
    written = []
    if args.onnx is not None:
        try:
            model = onnx_model(arrays)
        except ImportError:
            print(
                "mjx-safe-sac-export: error: --onnx needs onnx: pip install -e '.[export]'", file=sys.stderr
            )
            return 2
        atomic_write_bytes(args.onnx, model.SerializeToString())
        written.append(str(args.onnx))
    if args.npz is not None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(args.npz, buf.getvalue())
        written.append(str(args.npz))
    source = "final" if run.checkpoint == "final" else f"checkpoint {run.checkpoint}"
    print(f"wrote {' and '.join(written)} ({run.path}, {source} policy)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
