r"""Copy the wheels the GPU machine needs, without the parts wpjax never imports.

    for p in mujoco==3.17.0 mujoco-mjx==3.17.0 glfw websockets trimesh imageio tqdm mctx chex \
             toolz; do
      python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        --platform manylinux1_x86_64 --platform any -d .whl "$p"
    done                                        # what the GPU image lacks, for Python 3.12
    python scripts/slim_wheels.py .whl .whl_min  # 35 MB -> 14 MB; carry .whl_min

The device tool sends the checkout (tracked files, about 32 MB with the shipped checkpoints)
plus the carried folders, 64 MiB in all. The MuJoCo pair is 33 MB as published, most of it a
GUI application (``mujoco/experimental``, 15 MB) and MJX's test models (``mujoco/mjx/test_data``,
6 MB); without them it is 11 MB. Every ``*.whl`` of SRC is copied to DST, those two folders
dropped from the MuJoCo and MJX wheels (and from their ``RECORD``), so that ``pip install
--no-index --no-deps`` installs them as before. Wheels that hold neither are copied unchanged.

The gym steps (gym-pusht, which imports no MuJoCo) carry their own folder instead:

    for p in gym-pusht "pymunk<7" pygame shapely gymnasium cffi pycparser farama-notifications \
             mctx chex toolz tqdm imageio; do
        python3 -m pip download ... -d .whl_gym "$p"; done  # flags as above
    python scripts/slim_wheels.py .whl_gym .whl_gym_min  # 18 MB -> 12 MB; carry .whl_gym_min

(chex, toolz, tqdm and imageio are the GPU image's other gaps, as in the MuJoCo folder; a
``.whl_gym_min`` made from the list without them lacks them: copy them in from ``.whl_min``.)

(pygame's docs, examples and tests dropped; gym-pusht asks for opencv-python, and the image's
opencv-python-headless gives it ``cv2``.)
"""

from __future__ import annotations

import shutil
import sys
import zipfile
from pathlib import Path

DROP = ("mujoco/experimental/", "mujoco/mjx/test_data/",
        # gym-pusht's renderer (the gym steps): pygame's HTML docs, examples and tests are
        # 5.8 of its 13.3 MiB, and nothing imports them
        "pygame/docs/", "pygame/examples/", "pygame/tests/")


def slim(src: Path, dst: Path) -> int:
    """Writes ``dst``, a copy of wheel ``src`` without the :data:`DROP` folders; returns how
    many files were dropped (0: the wheel is copied as it is)."""
    with zipfile.ZipFile(src) as zin:
        names = [i.filename for i in zin.infolist()]
        dropped = sum(n.startswith(DROP) for n in names)
        if not dropped:
            shutil.copyfile(src, dst)
            return 0
        tmp = dst.with_name(dst.name + ".tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
            for info in zin.infolist():
                if info.filename.startswith(DROP):
                    continue
                data = zin.read(info.filename)
                if info.filename.endswith(".dist-info/RECORD"):
                    lines = [x for x in data.decode().splitlines() if not x.startswith(DROP)]
                    data = ("\n".join(lines) + "\n").encode()
                zout.writestr(info, data)
    tmp.replace(dst)
    return dropped


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.split("\n\n")[1], file=sys.stderr)
        return 2
    src, dst = Path(argv[0]), Path(argv[1])
    wheels = sorted(src.glob("*.whl"))
    if not wheels:
        print(f"error: no *.whl in {src}", file=sys.stderr)
        return 2
    dst.mkdir(parents=True, exist_ok=True)
    for w in wheels:
        n = slim(w, dst / w.name)
        size = (dst / w.name).stat().st_size / 2**20
        print(f"{w.name}: {size:.1f} MiB" + (f" ({n} files dropped)" if n else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
