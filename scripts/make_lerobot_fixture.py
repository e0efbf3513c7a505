r"""Write the small LeRobot dataset under ``tests/fixtures/lerobot_pusher`` with LeRobot's own code.

The fixture lets the importer (:mod:`wpjax.data.lerobot`) be tested on files that LeRobot
itself wrote, while the tests need neither LeRobot nor torch. It was made once, with
``lerobot==0.4.4`` (the on-disk format ``codebase_version`` "v3.0": parquet tables, one AV1 MP4
per camera holding every episode, and ``meta/``), and committed. To make it again, in a
throwaway environment (LeRobot pins its own torch)::

    python3.11 -m venv runs/lerobot-venv
    runs/lerobot-venv/bin/pip install lerobot==0.4.4
    runs/lerobot-venv/bin/python scripts/make_lerobot_fixture.py --out tests/fixtures/lerobot_pusher

The content is a synthetic, gym-pusht-like pusher (NumPy only, no simulator): a blue disc on a
512 x 512-unit board, next to a red T that the disc does not touch, seen by two cameras of
different sizes. Per step ``t`` (``fps`` 10):

- ``observation.state`` float32 [2]: the disc's position (x, y) in board units,
- ``action`` float32 [2]: the *target position* the disc is sent to; the disc reaches it
  exactly, so ``observation.state[t + 1] == action[t]`` within an episode (what the importer's
  position-to-velocity converter is checked against),
- ``observation.images.top`` video 96 x 96 x 3: the board seen from above,
- ``observation.images.side`` video 72 x 96 x 3: the board mirrored left-right and squeezed
  vertically (another camera, another size),
- ``observation.images.wrist`` image 32 x 32 x 3 (PNG inside the parquet table, lossless): the
  board from above at low resolution,
- ``task``: "push the T".

Three episodes of 24, 30 and 36 steps, deterministic from ``--seed``.

The committed copy was made on a CPU-only machine in a Python 3.11 venv holding torch 2.13.0
(CPU) and torchvision 0.28.0, with ``pip install --no-deps lerobot==0.4.4`` plus the packages
its dataset code imports (datasets, huggingface-hub<0.36, av<16, pyarrow, pandas, jsonlines,
draccus, einops, accelerate, ...); only writing is used, and LeRobot encodes the videos with
PyAV's SVT-AV1 (its defaults: crf 30, a keyframe every 2 frames, yuv420p).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

BOARD = 512.0  # board units, as in gym-pusht
FPS = 10
LENGTHS = (24, 30, 36)
TASK = "push the T"


def draw(pos: np.ndarray, t_pos: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 [height, width, 3] view of the board: background, red T, blue disc at ``pos``."""
    ys = (np.arange(height) + 0.5) * BOARD / height
    xs = (np.arange(width) + 0.5) * BOARD / width
    gx, gy = np.meshgrid(xs, ys)
    img = np.empty((height, width, 3), np.float32)
    img[:] = (235, 235, 227)
    tx, ty = t_pos
    bar = (np.abs(gx - tx) < 60) & (gy >= ty) & (gy < ty + 30)
    stem = (np.abs(gx - tx) < 15) & (gy >= ty + 30) & (gy < ty + 120)
    img[bar | stem] = (224, 82, 56)
    disc = (gx - pos[0]) ** 2 + (gy - pos[1]) ** 2 < 30.0**2
    img[disc] = (51, 107, 235)
    return img.astype(np.uint8)


def episode(rng: np.random.Generator, length: int) -> dict[str, np.ndarray]:
    """States, target-position actions and both camera streams of one episode."""
    pos = rng.uniform(100, 412, size=2)
    vel = np.zeros(2)
    t_pos = rng.uniform(150, 330, size=2)
    states, actions = [], []
    for _ in range(length):
        vel = 0.8 * vel + rng.normal(0, 60, size=2)  # units/s, smooth
        target = np.clip(pos + vel / FPS, 40, BOARD - 40)
        states.append(pos.copy())
        actions.append(target.copy())
        pos = target
    states = np.asarray(states, np.float32)
    actions = np.asarray(actions, np.float32)
    # The disc is drawn at the float32 state, so images, state and actions agree exactly.
    top = np.stack([draw(s, t_pos, 96, 96) for s in states])
    side = np.stack([draw(s, t_pos, 72, 96)[:, ::-1] for s in states])
    wrist = np.stack([draw(s, t_pos, 32, 32) for s in states])
    return {"state": states, "action": actions, "top": top, "side": side, "wrist": wrist}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="dataset directory to create (replaced)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # only this script needs it

    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    features = {
        "observation.images.top": {"dtype": "video", "shape": (96, 96, 3),
                                   "names": ["height", "width", "channels"]},
        "observation.images.side": {"dtype": "video", "shape": (72, 96, 3),
                                    "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (32, 32, 3),
                                     "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    ds = LeRobotDataset.create("wpjax/pusher_fixture", fps=FPS, features=features, root=out,
                               robot_type="pusher", use_videos=True)
    rng = np.random.default_rng(args.seed)
    for length in LENGTHS:
        ep = episode(rng, length)
        for t in range(length):
            ds.add_frame({
                "observation.images.top": ep["top"][t],
                "observation.images.side": ep["side"][t],
                "observation.images.wrist": ep["wrist"][t],
                "observation.state": ep["state"][t],
                "action": ep["action"][t],
                "task": TASK,
            })
        ds.save_episode()
    ds.finalize()
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {out}: {len(LENGTHS)} episodes, {sum(LENGTHS)} frames, {size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
