"""scripts/slim_wheels.py: the device wheels without MuJoCo's GUI app, MJX's test models and
pygame's docs, examples and tests."""

import zipfile

from scripts import load_script

slim_wheels = load_script("slim_wheels", "scripts/slim_wheels.py")


def test_drops_the_unused_folders_from_files_and_record(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    files = {"mujoco/__init__.py": "x", "mujoco/experimental/studio/app.so": "big",
             "mujoco/mjx/test_data/model.xml": "<mujoco/>", "mujoco/mjx/_src/io.py": "y"}
    record = "".join(f"{n},sha256=abc,1\n" for n in files) + "m-1.dist-info/RECORD,,\n"
    with zipfile.ZipFile(src / "m-1-py3-none-any.whl", "w") as z:
        for n, text in files.items():
            z.writestr(n, text)
        z.writestr("m-1.dist-info/RECORD", record)
    with zipfile.ZipFile(src / "other-1-py3-none-any.whl", "w") as z:
        z.writestr("other/__init__.py", "")
    assert slim_wheels.main([str(src), str(dst)]) == 0
    with zipfile.ZipFile(dst / "m-1-py3-none-any.whl") as z:
        names = set(z.namelist())
        kept_record = z.read("m-1.dist-info/RECORD").decode()
    assert names == {"mujoco/__init__.py", "mujoco/mjx/_src/io.py", "m-1.dist-info/RECORD"}
    assert "experimental" not in kept_record and "test_data" not in kept_record
    assert "mujoco/mjx/_src/io.py,sha256=abc,1" in kept_record
    assert (dst / "other-1-py3-none-any.whl").read_bytes() == (
        src / "other-1-py3-none-any.whl").read_bytes()  # fmt: skip
    assert slim_wheels.main([str(tmp_path / "none"), str(dst)]) == 2


def test_drops_pygames_docs_examples_and_tests_for_the_gym_steps(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    files = ["pygame/__init__.py", "pygame/draw.so", "pygame/docs/index.html",
             "pygame/examples/aliens.py", "pygame/tests/draw_test.py", "pygame.libs/libSDL2.so"]
    with zipfile.ZipFile(src / "pygame-2-cp312-cp312-x.whl", "w") as z:
        for n in files:
            z.writestr(n, "x")
        z.writestr("pygame-2.dist-info/RECORD", "".join(f"{n},,\n" for n in files))
    assert slim_wheels.main([str(src), str(dst)]) == 0
    with zipfile.ZipFile(dst / "pygame-2-cp312-cp312-x.whl") as z:
        assert set(z.namelist()) == {"pygame/__init__.py", "pygame/draw.so",
                                     "pygame.libs/libSDL2.so", "pygame-2.dist-info/RECORD"}
        assert "docs" not in z.read("pygame-2.dist-info/RECORD").decode()
