"""Installed as sitecustomize.py in the nerfstudio bench venv only (see bench/setup_nerfstudio.sh).

torchmetrics' LearnedPerceptualImagePatchSimilarity downloads AlexNet weights when it is built; there is
no network here, so it is replaced by a module that returns 0. Nothing else in nerfstudio is changed."""
try:
    import torch
    import torchmetrics.image.lpip as _lpip

    class _NoLPIPS(torch.nn.Module):
        def __init__(self, *args, **kwargs):
            super().__init__()

        def forward(self, *args, **kwargs):
            return torch.zeros(())

    _lpip.LearnedPerceptualImagePatchSimilarity = _NoLPIPS
    import torchmetrics.image as _img

    _img.LearnedPerceptualImagePatchSimilarity = _NoLPIPS
except Exception:  # the venv is still usable for anything that does not build LPIPS
    pass

# torch >= 2.6 loads checkpoints with weights_only=True; nerfstudio 1.1.5's own checkpoints hold numpy
# scalars (the step counter), so ns-eval fails to load what ns-train just wrote. Allow exactly those
# numpy types (still no arbitrary code), rather than turning weights_only off.
try:
    import numpy as _np
    import torch as _torch

    _safe = [_np.dtype, type(_np.dtype("float64")), type(_np.dtype("int64"))]
    try:
        from numpy._core.multiarray import scalar as _scalar
    except ImportError:
        from numpy.core.multiarray import scalar as _scalar
    _safe.append(_scalar)
    _torch.serialization.add_safe_globals(_safe)
except Exception:
    pass
