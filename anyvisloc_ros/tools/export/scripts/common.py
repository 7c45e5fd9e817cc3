"""Shared pieces of the export step: the test images, the ONNX export call and the checks."""
from __future__ import annotations

import dataclasses
import math
import time
import traceback
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

OPSET = 17
LOG_FLOOR = -50.0


@dataclasses.dataclass
class ExportResult:
    exporter: str          # 'dynamo' | 'torchscript'
    seconds: float
    dynamo_error: str | None = None


def test_image(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """Deterministic textured RGB image [1,3,H,W] in [0,1]: multi-octave noise + shapes.

    Random but seeded, so every run checks the same pixels; corners and blobs give the
    detectors real structure at every scale.
    """
    rng = np.random.default_rng(seed)
    img = torch.zeros(1, 3, h, w)
    for i, cell in enumerate((64, 32, 16, 8, 4)):
        g = torch.from_numpy(rng.random((1, 3, h // cell + 2, w // cell + 2), dtype=np.float32))
        img += F.interpolate(g, size=(h, w), mode='bicubic', align_corners=False) * (0.5 ** i)
    img = (img - img.min()) / (img.max() - img.min())
    arr = 0.3 + 0.4 * img[0].permute(1, 2, 0).numpy().copy()
    # opaque, hard-edged shapes: ALIKED fires on corners and barely on smooth noise alone
    for _ in range(max(16, h * w // 500)):
        y0, x0 = int(rng.integers(0, h)), int(rng.integers(0, w))
        hh, ww = int(rng.integers(3, max(4, h // 6))), int(rng.integers(3, max(4, w // 6)))
        color = rng.random(3, dtype=np.float32)
        if rng.random() < 0.7:
            arr[y0:y0 + hh, x0:x0 + ww] = color
        else:
            yy, xx = np.ogrid[:h, :w]
            arr[(yy - y0) ** 2 + (xx - x0) ** 2 <= (min(hh, ww) // 2) ** 2] = color
    return torch.from_numpy(np.clip(arr, 0, 1)).permute(2, 0, 1)[None].contiguous()


def warp_image(img: torch.Tensor, angle_deg: float = 8.0, scale: float = 0.92,
               shift=(0.03, -0.02)) -> torch.Tensor:
    """A second view of the test image (similarity warp) so matcher checks see real matches."""
    a = math.radians(angle_deg)
    theta = torch.tensor([[scale * math.cos(a), -scale * math.sin(a), shift[0]],
                          [scale * math.sin(a), scale * math.cos(a), shift[1]]], dtype=torch.float32)[None]
    grid = F.affine_grid(theta, list(img.shape), align_corners=False)
    return F.grid_sample(img, grid, mode='bilinear', padding_mode='reflection', align_corners=False)


def export_onnx(module: torch.nn.Module, args: tuple, path: Path, input_names: list[str],
                output_names: list[str], dynamic_shapes, dynamic_axes) -> ExportResult:
    """Export with the dynamo exporter; fall back to the TorchScript one if it fails."""
    module.eval()
    t0 = time.perf_counter()
    try:
        # the dynamo exporter's native opset is 18; its own down-conversion trips over Reduce*
        # axes inputs before constant folding, so we convert the optimized graph ourselves
        prog = torch.onnx.export(module, args, None, dynamo=True, opset_version=18,
                                 input_names=input_names, output_names=output_names,
                                 dynamic_shapes=dynamic_shapes, external_data=False, optimize=True)
        prog.save(str(path), external_data=False)
        to_opset(path, OPSET)
        return ExportResult('dynamo', time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 -- any dynamo failure means: try the other exporter
        err = f'{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ""}'
        cause = e.__cause__
        while cause is not None and cause.__cause__ is not None:
            cause = cause.__cause__
        if cause is not None:
            err += f' (cause: {type(cause).__name__}: {str(cause)[:300]})'
            tb = traceback.format_exception(type(cause), cause, cause.__traceback__)
            print(''.join(tb[-6:]), flush=True)
        print(f'    dynamo export failed ({err}); falling back to TorchScript', flush=True)
    t0 = time.perf_counter()
    torch.onnx.export(module, args, str(path), dynamo=False, opset_version=OPSET,
                      input_names=input_names, output_names=output_names,
                      dynamic_axes=dynamic_axes, do_constant_folding=True)
    return ExportResult('torchscript', time.perf_counter() - t0, dynamo_error=err)


def to_opset(path: Path, opset: int) -> None:
    """Convert an ONNX file to ``opset`` in place and validate it."""
    import onnx
    from onnx import version_converter
    model = onnx.load(str(path))
    if model.opset_import[0].version != opset:
        model = version_converter.convert_version(model, opset)
        # onnx's 18->17 adapter leaves ReduceMean/Max/L2's 'noop_with_empty_axes' behind (only
        # ReduceSum has it before 18); it is inert at its default 0, anything else is an error
        for node in model.graph.node:
            if node.op_type.startswith('Reduce') and node.op_type != 'ReduceSum':
                attrs = [a for a in node.attribute if a.name == 'noop_with_empty_axes']
                if any(a.i != 0 for a in attrs):
                    raise RuntimeError(f'{path.name}: {node.name} needs noop_with_empty_axes')
                keep = [a for a in node.attribute if a.name != 'noop_with_empty_axes']
                del node.attribute[:]
                node.attribute.extend(keep)
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def ort_session(path: Path, threads: int = 0):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.enable_cpu_mem_arena = False
    return ort.InferenceSession(str(path), so, providers=['CPUExecutionProvider'])


def run_ort(sess, feeds: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    names = [o.name for o in sess.get_outputs()]
    outs = sess.run(names, {k: v.detach().cpu().numpy() for k, v in feeds.items()})
    return dict(zip(names, outs))


def max_abs(a, b) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise CheckError(f'shape mismatch {a.shape} vs {b.shape}')
    return float(np.abs(a - b).max()) if a.size else 0.0


class CheckError(RuntimeError):
    pass


def compare_keypoint_sets(name: str, ref: dict[str, np.ndarray], got: dict[str, np.ndarray],
                          match_px: float = 0.05, min_overlap: float = 0.98) -> float:
    """Pair ONNX and PyTorch keypoints by position, then compare scores and descriptors.

    The two sets may order ties differently (and so differ at the top-k cut); we require
    nearly all keypoints to coincide; the worst paired difference is returned for the installer's
    per-kind bound.
    """
    rk, gk = ref['keypoints'], got['keypoints']
    if len(rk) == 0 or len(gk) == 0:
        raise CheckError(f'{name}: empty keypoint set (torch {len(rk)}, onnx {len(gk)})')
    d2 = ((gk[:, None, :].astype(np.float64) - rk[None, :, :]) ** 2).sum(-1)
    j = d2.argmin(1)
    ok = np.sqrt(d2[np.arange(len(gk)), j]) <= match_px
    overlap = ok.sum() / max(len(rk), len(gk))
    if overlap < min_overlap:
        raise CheckError(f'{name}: only {overlap:.1%} of keypoints coincide '
                         f'(torch {len(rk)}, onnx {len(gk)})')
    diff = max(max_abs(gk[ok], rk[j[ok]]), max_abs(got['scores'][ok], ref['scores'][j[ok]]),
               max_abs(got['descriptors'][ok], ref['descriptors'][j[ok]]))
    return diff


def require(name: str, diff: float) -> float:
    """A finite difference, or the export stops here.

    The bound itself depends on the model's kind and lives with the installer
    (``export_models.MAX_ABS_DIFF``), which rejects an export above it; one table, not two.
    """
    if not math.isfinite(diff):
        raise CheckError(f'{name}: ONNX and PyTorch outputs differ by {diff} (not finite)')
    return diff
