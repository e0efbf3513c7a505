"""Look at a dataset: a PNG contact sheet and an animated GIF.

Command line::

    python -m wpjax.data.view data/push_t_play --sheet out/push_t_sheet.png \
        --gif out/push_t.gif

The sheet has one row per episode (up to ``--rows``) and ``--cols`` frames spaced ``--stride``
steps apart; the GIF tiles the first ``--gif-steps`` steps of up to ``--gif-episodes`` episodes
side by side. Multi-view frames are shown with the views side by side.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from wpjax.data.format import load_dataset
from wpjax.fileio import atomic_path


def _views_side_by_side(frames: np.ndarray) -> np.ndarray:
    """``[..., H, W, 3 * V]`` -> ``[..., H, V * W, 3]``."""
    v = frames.shape[-1] // 3
    return np.concatenate([frames[..., 3 * i: 3 * i + 3] for i in range(v)], axis=-2)


def _atomic_save(img_or_frames, path: Path, **kw) -> None:
    with atomic_path(path) as tmp:
        if isinstance(img_or_frames, list):
            img_or_frames[0].save(tmp, save_all=True, append_images=img_or_frames[1:], **kw)
        else:
            img_or_frames.save(tmp, **kw)


def contact_sheet(frames_by_episode: list[np.ndarray], cols: int, stride: int,
                  scale: int = 2, pad: int = 2) -> Image.Image:
    """Grid image: a row per episode, ``cols`` frames ``stride`` steps apart."""
    rows = []
    for fr in frames_by_episode:
        idx = np.arange(cols) * stride
        idx = idx[idx < len(fr)]
        tiles = _views_side_by_side(np.asarray(fr[idx]))  # [n, H, W', 3]
        h, w = tiles.shape[1:3]
        row = np.full((h, cols * (w + pad), 3), 255, np.uint8)
        for j, tile in enumerate(tiles):
            row[:, j * (w + pad): j * (w + pad) + w] = tile
        rows.append(row)
    h = rows[0].shape[0]
    sheet = np.full((len(rows) * (h + pad), rows[0].shape[1], 3), 255, np.uint8)
    for i, row in enumerate(rows):
        sheet[i * (h + pad): i * (h + pad) + h] = row
    img = Image.fromarray(sheet)
    return img.resize((img.width * scale, img.height * scale), Image.NEAREST)


def animation(frames_by_episode: list[np.ndarray], steps: int, scale: int = 3,
              pad: int = 2) -> list[Image.Image]:
    """GIF frames tiling several episodes side by side."""
    n = min(steps, min(len(f) for f in frames_by_episode))
    clips = [_views_side_by_side(np.asarray(f[:n])) for f in frames_by_episode]
    h, w = clips[0].shape[1:3]
    out = []
    for t in range(n):
        canvas = np.full((h, len(clips) * (w + pad) - pad, 3), 255, np.uint8)
        for i, c in enumerate(clips):
            canvas[:, i * (w + pad): i * (w + pad) + w] = c[t]
        img = Image.fromarray(canvas)
        out.append(img.resize((img.width * scale, img.height * scale), Image.NEAREST))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wpjax.data.view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset")
    p.add_argument("--sheet", help="PNG contact sheet to write")
    p.add_argument("--gif", help="animated GIF to write")
    p.add_argument("--rows", type=int, default=6)
    p.add_argument("--cols", type=int, default=12)
    p.add_argument("--stride", type=int, default=5)
    p.add_argument("--gif-episodes", type=int, default=4)
    p.add_argument("--gif-steps", type=int, default=120)
    args = p.parse_args(argv)
    if not args.sheet and not args.gif:
        p.error("give --sheet and/or --gif")
    ds = load_dataset(args.dataset, verify=False)
    eps = [ds.episode(i)["frames"] for i in range(min(args.rows, ds.num_episodes))]
    if args.sheet:
        _atomic_save(contact_sheet(eps, args.cols, args.stride), Path(args.sheet))
        print(f"wrote {args.sheet}")
    if args.gif:
        frames = animation(eps[: args.gif_episodes], args.gif_steps)
        ms = int(round(1000 * float(ds.metadata.get("dt", 0.18))))
        _atomic_save(frames, Path(args.gif), duration=ms, loop=0)
        print(f"wrote {args.gif} ({len(frames)} frames)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
