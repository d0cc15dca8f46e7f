"""BEV masks <-> the segmentation form DriveAdapter's student predicts (layout.seg_classes()).

Mixed-value channels split into one binary class per value (lane: broken 120 / solid 255; traffic lights:
green 80 / yellow 170 / red 255); the route channel is drawn, not predicted, so it is not a class and comes
back from the caller in `from_segmentation`.

Every function takes numpy arrays or torch tensors, with any leading batch dimensions (..., C|K, H, W).

Merging predictions back into teacher masks (`from_segmentation`):
  mode="hard"  a pixel of a channel takes the value of its most probable class when that probability is
               >= 0.5, else 0 (uint8). Exact inverse of to_segmentation on binary input.
  mode="soft"  expected value: channel = sum_k p_k * value_k, clipped to [0, 255] (float, differentiable
               in torch), for feeding probabilities straight into the frozen teacher.
"""
from __future__ import annotations

import numpy as np

from schemas import BevLayout, get_layout
from schemas.errors import DrivekitError

HARD_THRESHOLD = 0.5


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _groups(layout: BevLayout) -> list[tuple[int, list[int], list[int]]]:
    """(channel, class indices, class values) for every channel that has classes."""
    by_channel: dict[int, tuple[list[int], list[int]]] = {}
    for k, sc in enumerate(layout.seg_classes()):
        ks, vs = by_channel.setdefault(sc.channel, ([], []))
        ks.append(k)
        vs.append(sc.value)
    return [(ch, ks, vs) for ch, (ks, vs) in sorted(by_channel.items())]


def _check(name: str, x, axis_len: int, what: str) -> None:
    if x.ndim < 3 or x.shape[-3] != axis_len:
        raise DrivekitError(f"{name} must have shape (..., {axis_len}, H, W) ({what}), got {tuple(x.shape)}")


def to_segmentation(masks, layout: BevLayout | None = None):
    """(..., C, H, W) uint8 masks -> (..., K, H, W) bool, K = len(layout.seg_classes())."""
    layout = layout or get_layout("roach15")
    _check("masks", masks, layout.num_channels, f"layout {layout.name} channels")
    classes = layout.seg_classes()
    if _is_torch(masks):
        import torch

        ch = torch.tensor([c.channel for c in classes], device=masks.device)
        val = torch.tensor([c.value for c in classes], device=masks.device, dtype=masks.dtype)
        return masks.index_select(-3, ch) == val.view(-1, 1, 1)
    masks = np.asarray(masks)
    ch = np.array([c.channel for c in classes])
    val = np.array([c.value for c in classes], dtype=masks.dtype)
    return np.take(masks, ch, axis=-3) == val[:, None, None]


def from_segmentation(seg, route_mask, layout: BevLayout | None = None, mode: str = "hard"):
    """(..., K, H, W) class maps (bool or probabilities in [0, 1]) + (..., H, W) route -> (..., C, H, W) masks.

    hard: uint8 (the teacher's stored input form); soft: float32 in [0, 255] (see module doc).
    `route_mask` is either 0/255 uint8 or bool/probability in [0, 1].
    """
    layout = layout or get_layout("roach15")
    if mode not in ("hard", "soft"):
        raise DrivekitError(f"unknown merge mode {mode!r}; use 'hard' or 'soft'")
    k = len(layout.seg_classes())
    _check("seg", seg, k, f"{k} classes of layout {layout.name}")
    if tuple(route_mask.shape) != tuple(seg.shape[:-3]) + tuple(seg.shape[-2:]):
        raise DrivekitError(f"route_mask has shape {tuple(route_mask.shape)}, expected "
                            f"{tuple(seg.shape[:-3]) + tuple(seg.shape[-2:])}")
    if _is_torch(seg):
        return _merge_torch(seg, route_mask, layout, mode)
    return _merge_numpy(np.asarray(seg), np.asarray(route_mask), layout, mode)


def _route_unit(route, is_uint8: bool):
    return route / 255.0 if is_uint8 else route


def _merge_numpy(seg: np.ndarray, route: np.ndarray, layout: BevLayout, mode: str) -> np.ndarray:
    lead, hw = seg.shape[:-3], seg.shape[-2:]
    is_u8 = route.dtype == np.uint8
    if mode == "soft":
        out = np.zeros(lead + (layout.num_channels,) + hw, np.float32)
        p = seg.astype(np.float32)
        for ch, ks, vs in _groups(layout):
            v = np.asarray(vs, np.float32)[:, None, None]
            out[..., ch, :, :] = np.clip((p[..., ks, :, :] * v).sum(-3), 0, 255)
        out[..., layout.route_channel, :, :] = 255.0 * np.clip(_route_unit(route.astype(np.float32), is_u8), 0, 1)
        return out
    out = np.zeros(lead + (layout.num_channels,) + hw, np.uint8)
    p = seg.astype(np.float32)
    for ch, ks, vs in _groups(layout):
        part = p[..., ks, :, :]
        best = part.argmax(axis=-3)
        best_p = np.take_along_axis(part, best[..., None, :, :], axis=-3)[..., 0, :, :]
        values = np.asarray(vs, np.uint8)[best]
        out[..., ch, :, :] = np.where(best_p >= HARD_THRESHOLD, values, 0)
    on = route > 0 if is_u8 else route >= HARD_THRESHOLD
    out[..., layout.route_channel, :, :] = np.where(on, 255, 0)
    return out


def _merge_torch(seg, route, layout: BevLayout, mode: str):
    import torch

    lead, hw = tuple(seg.shape[:-3]), tuple(seg.shape[-2:])
    is_u8 = route.dtype == torch.uint8
    if mode == "soft":
        p = seg.float()
        chans = [torch.zeros(lead + hw, device=seg.device)] * layout.num_channels
        for ch, ks, vs in _groups(layout):
            v = torch.tensor(vs, dtype=torch.float32, device=seg.device).view(-1, 1, 1)
            chans[ch] = (p[..., ks, :, :] * v).sum(-3).clamp(0, 255)
        chans[layout.route_channel] = 255.0 * _route_unit(route.float(), is_u8).clamp(0, 1)
        return torch.stack(chans, -3)
    out = torch.zeros(lead + (layout.num_channels,) + hw, dtype=torch.uint8, device=seg.device)
    p = seg.float()
    for ch, ks, vs in _groups(layout):
        best_p, best = p[..., ks, :, :].max(dim=-3)
        values = torch.tensor(vs, dtype=torch.uint8, device=seg.device)[best]
        out[..., ch, :, :] = torch.where(best_p >= HARD_THRESHOLD, values, torch.zeros_like(values))
    r = (route > 0) if is_u8 else (route >= HARD_THRESHOLD)
    out[..., layout.route_channel, :, :] = r.to(torch.uint8) * 255
    return out
