"""CPU runtimes for the CLIP image tower: ms/image and cosine to fp32 torch eager, side by side in one run.

Run: ``PYTHONPATH=. python bench/bench_encoder_runtimes.py [--threads 2] [--rounds 10]``
(optional packages: ``pip install onnxruntime openvino onnx onnxscript``; a runtime whose package is
missing or whose export fails is reported as skipped, the others still run).

Measures ``model.visual`` of ``openclip:ViT-B-32@random`` (random weights cost the same as pretrained
ones) on fixed random 224x224 frames already preprocessed (the PIL transform is the same for every
runtime, so it is left out), at batch 1 and 8, for:

* ``eager``        fp32 torch, the reference (what ``OpenClipEncoder`` runs today);
* ``channels_last`` the same with the model and input in channels-last memory format;
* ``compile``      ``torch.compile`` (inductor, static shapes; compile time reported separately);
* ``int8_dynamic`` ``torch.ao.quantization.quantize_dynamic`` on the ``nn.Linear`` layers;
* ``onnxruntime``  the tower exported with ``torch.onnx.export``, ORT CPU provider, all graph optimisations;
* ``ort_int8``     that ONNX file through ``onnxruntime.quantization.quantize_dynamic`` (an extra);
* ``openvino``     the ONNX file compiled by OpenVINO for CPU (f32 inference precision, one static-shape
  model per batch size);
* ``openvino_dyn`` the same with the batch dimension left dynamic (one compiled model for every size).

Timing: after warm-up calls, every round times one call of each runtime in turn, so load from other
processes on the machine hits all runtimes alike; the table shows the median per image (and the
fastest), the speed ratio to eager, and the lowest per-image cosine to the eager embeddings.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

Runner = Callable[[object], np.ndarray]  # a (B, 3, S, S) float32 torch tensor -> (B, D) features


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.sum(a * b, axis=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="openclip:ViT-B-32@random")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 1])
    ap.add_argument("--rounds", type=int, default=6, help="timed calls per runtime and batch (interleaved)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument(
        "--only",
        nargs="+",
        default=None,
        help="subset of: eager channels_last compile int8_dynamic onnxruntime ort_int8 openvino openvino_dyn",
    )
    ap.add_argument("--workdir", default=None, help="where the ONNX files go (default: a temporary folder)")
    args = ap.parse_args()
    t_start = time.perf_counter()

    import torch

    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)

    from marvl_envs.encoders.openclip import load_openclip
    from marvl_envs.encoders.spec import parse_backbone

    parsed = parse_backbone(args.spec)
    assert parsed.kind == "openclip" and parsed.arch and parsed.weights, "--spec must be an openclip: spec"
    model, preprocess, _, _ = load_openclip(parsed.arch, parsed.weights)
    visual = model.visual.eval().requires_grad_(False)
    del model  # the text tower is not measured

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (max(args.batches), 224, 224, 3), dtype=np.uint8)
    from PIL import Image

    pixels = torch.stack([preprocess(Image.fromarray(f)) for f in frames]).contiguous()
    inputs = {b: pixels[:b].contiguous() for b in args.batches}
    size = tuple(pixels.shape[1:])

    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="marvl_runtimes_"))
    workdir.mkdir(parents=True, exist_ok=True)
    onnx_path = workdir / "visual.onnx"

    print(f"{args.spec} image tower, input {size}, batches {args.batches}, torch {torch.__version__}")
    print(f"threads: torch {torch.get_num_threads()} (interop 1), ORT/OpenVINO {args.threads}; cpus {os.cpu_count()}")
    print(f"load average at start {os.getloadavg()[0]:.2f}")

    # ---- builders: each returns {batch: runner} (OpenVINO compiles one static model per batch) ----
    def torch_runner(module: torch.nn.Module, channels_last: bool = False) -> Runner:
        def run(x: object) -> np.ndarray:
            assert isinstance(x, torch.Tensor)
            if channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            with torch.inference_mode():
                return module(x).float().numpy()

        return run

    def build_eager() -> dict[int, Runner]:
        return dict.fromkeys(args.batches, torch_runner(visual))

    def build_channels_last() -> dict[int, Runner]:
        import copy

        m = copy.deepcopy(visual).to(memory_format=torch.channels_last)
        return dict.fromkeys(args.batches, torch_runner(m, channels_last=True))

    def build_compile() -> dict[int, Runner]:
        compiled = torch.compile(visual, dynamic=False)
        run = torch_runner(compiled)  # type: ignore[arg-type]
        for b in args.batches:  # compile every shape here so compile time is not timed as a call
            run(inputs[b])
        return dict.fromkeys(args.batches, run)

    def build_int8() -> dict[int, Runner]:
        import copy

        from torch.ao.quantization import quantize_dynamic

        with warnings.catch_warnings():  # torch.ao.quantization's deprecation notices
            warnings.simplefilter("ignore")
            q = quantize_dynamic(copy.deepcopy(visual), {torch.nn.Linear}, dtype=torch.qint8)
        return dict.fromkeys(args.batches, torch_runner(q))

    def export_onnx() -> Path:
        if onnx_path.exists():
            return onnx_path
        example = (inputs[max(args.batches)],)
        logging.getLogger("onnxscript").setLevel(logging.ERROR)  # one "skipping constant folding" line per layer
        try:  # the dynamo exporter (default in torch >= 2.9), batch dimension dynamic
            batch = torch.export.Dim("batch", min=1, max=1024)
            torch.onnx.export(
                visual,
                example,
                str(onnx_path),
                dynamo=True,
                input_names=["pixels"],
                output_names=["features"],
                dynamic_shapes=({0: batch},),
                external_data=False,
                verbose=False,
            )
            how = "dynamo"
        except Exception as e:  # fall back to the TorchScript exporter
            print(f"  dynamo ONNX export failed ({type(e).__name__}: {str(e)[:200]}); trying dynamo=False")
            torch.onnx.export(
                visual,
                example,
                str(onnx_path),
                dynamo=False,
                input_names=["pixels"],
                output_names=["features"],
                dynamic_axes={"pixels": {0: "batch"}, "features": {0: "batch"}},
                opset_version=17,
            )
            how = "torchscript"
        print(f"  exported {onnx_path} ({onnx_path.stat().st_size / 2**20:.0f} MiB, {how} exporter)")
        return onnx_path

    def ort_session(path: Path) -> Runner:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = args.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        name = sess.get_inputs()[0].name

        def run(x: object) -> np.ndarray:
            assert isinstance(x, torch.Tensor)
            return np.asarray(sess.run(None, {name: x.numpy()})[0], dtype=np.float32)

        return run

    def build_ort() -> dict[int, Runner]:
        import onnxruntime  # noqa: F401  # skip cleanly before exporting when it is missing

        return dict.fromkeys(args.batches, ort_session(export_onnx()))

    def build_ort_int8() -> dict[int, Runner]:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        src = export_onnx()
        dst = workdir / "visual.int8.onnx"
        if not dst.exists():
            pre = workdir / "visual.pre.onnx"
            try:  # shape inference + graph cleanup, as ORT recommends before quantising
                from onnxruntime.quantization.shape_inference import quant_pre_process

                quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
                src = pre
            except Exception as e:
                print(f"  ORT quant pre-processing skipped ({type(e).__name__}: {str(e)[:120]})")
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
        return dict.fromkeys(args.batches, ort_session(dst))

    def build_openvino(static: bool = True) -> dict[int, Runner]:
        import openvino as ov

        core = ov.Core()
        out: dict[int, Runner] = {}
        for b in args.batches if static else args.batches[:1]:
            m = core.read_model(str(export_onnx()))
            if static:
                m.reshape({m.inputs[0].get_any_name(): [b, *size]})
            cfg = {
                "INFERENCE_NUM_THREADS": args.threads,
                "PERFORMANCE_HINT": "LATENCY",
                "INFERENCE_PRECISION_HINT": "f32",
            }
            req = core.compile_model(m, "CPU", cfg).create_infer_request()

            def run(x: object, req: object = req) -> np.ndarray:
                assert isinstance(x, torch.Tensor)
                req.infer({0: x.numpy()})  # type: ignore[attr-defined]
                return np.array(req.get_output_tensor(0).data, dtype=np.float32)  # type: ignore[attr-defined]

            out[b] = run
        return out if static else dict.fromkeys(args.batches, out[args.batches[0]])

    builders: dict[str, Callable[[], dict[int, Runner]]] = {
        "eager": build_eager,
        "channels_last": build_channels_last,
        "compile": build_compile,
        "int8_dynamic": build_int8,
        "onnxruntime": build_ort,
        "ort_int8": build_ort_int8,
        "openvino": build_openvino,
        "openvino_dyn": lambda: build_openvino(static=False),
    }
    names = ["eager"] + [n for n in (args.only or builders) if n in builders and n != "eager"]
    runners: dict[str, dict[int, Runner]] = {}
    setup_s: dict[str, float] = {}
    skipped: dict[str, str] = {}
    print("\nsetup")
    for n in names:
        t = time.perf_counter()
        try:
            runners[n] = builders[n]()
        except ImportError as e:
            skipped[n] = f"not installed ({e.name or e})"
        except Exception as e:
            skipped[n] = f"failed: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}"
        setup_s[n] = time.perf_counter() - t
        print(f"  {n:<14} {setup_s[n]:6.1f} s  {skipped.get(n, 'ok')}")

    # ---- accuracy: every runtime on the same frames vs eager ----
    ref = {b: runners["eager"][b](inputs[b]) for b in args.batches}
    min_cos: dict[str, float] = {}
    for n, rs in list(runners.items()):
        try:
            min_cos[n] = min(float(cosines(rs[b](inputs[b]), ref[b]).min()) for b in args.batches)
        except Exception as e:
            skipped[n] = f"failed at run: {type(e).__name__}: {str(e)[:160]}"
            del runners[n]

    # ---- speed: warm-up, then interleaved rounds ----
    times: dict[tuple[str, int], list[float]] = {}
    loads: list[float] = []
    for b in args.batches:
        x = inputs[b]
        for rs in runners.values():
            for _ in range(args.warmup):
                rs[b](x)
        for _ in range(args.rounds):
            loads.append(os.getloadavg()[0])
            for n, rs in runners.items():
                t = time.perf_counter()
                rs[b](x)
                times.setdefault((n, b), []).append(time.perf_counter() - t)

    def ms(n: str, b: int, f: Callable[[list[float]], float] = statistics.median) -> float:
        return 1e3 * f(times[(n, b)]) / b

    print(f"\nms/image, median of {args.rounds} interleaved calls (fastest in brackets); ratio = eager median / median")
    head = f"{'runtime':<14}" + "".join(f"{f'batch {b}':>22}{'ratio':>7}" for b in args.batches)
    print(head + f"{'min cosine':>12}{'setup s':>9}")
    for n in runners:
        row = f"{n:<14}"
        for b in args.batches:
            cell = f"{ms(n, b):.1f} ({ms(n, b, min):.1f})"
            row += f"{cell:>22}{ms('eager', b) / ms(n, b):>6.2f}x"
        print(row + f"{min_cos[n]:>12.6f}{setup_s[n]:>9.1f}")
    for n, why in skipped.items():
        print(f"{n:<14} skipped: {why}")

    bmax = max(args.batches)
    wins = [n for n in runners if n != "eager" and ms("eager", bmax) / ms(n, bmax) >= 1.5 and min_cos[n] >= 0.999]
    print(f"\nadoption bar (>= 1.5x at batch {bmax} and cosine >= 0.999): {', '.join(wins) if wins else 'none met'}")
    print(
        f"load average during timing: min {min(loads):.2f} max {max(loads):.2f}; at end {os.getloadavg()[0]:.2f}; "
        f"total {time.perf_counter() - t_start:.0f} s"
    )


if __name__ == "__main__":
    main()
