"""The built wheel itself: a manylinux tag auditwheel accepts, and a fresh venv that trains and
plots with it while seeing neither the Rust toolchain nor the system's font libraries.

CI (`.ci/run`) sets GAC_WHEEL to the wheel it built; without it these tests skip, since a wheel
installed in development mode has no file to check.
"""

import json
import os
import pathlib
import subprocess
import sys
import zipfile

import pytest

WHEEL = os.environ.get("GAC_WHEEL")
pytestmark = pytest.mark.skipif(not WHEEL, reason="GAC_WHEEL is not set (CI sets it to the built wheel)")


@pytest.fixture(scope="module")
def wheel() -> pathlib.Path:
    p = pathlib.Path(WHEEL)
    # Set but missing is a broken CI step, not a reason to skip.
    assert p.is_file(), f"GAC_WHEEL={WHEEL} does not exist"
    return p


def test_auditwheel_accepts_the_wheel_as_manylinux(wheel):
    assert "-manylinux" in wheel.name, wheel.name
    auditwheel = pytest.importorskip("auditwheel")
    out = subprocess.run(
        [sys.executable, "-m", "auditwheel", "show", str(wheel)], capture_output=True, text=True, check=True
    ).stdout
    assert "is consistent with" in out and '"manylinux_' in out, out
    # auditwheel lists any library outside the manylinux policy as one the wheel would need grafted.
    assert "libfontconfig" not in out and "libfreetype" not in out, out
    del auditwheel


def test_the_module_links_only_glibc_and_libgcc_and_carries_its_licences(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = [n for n in z.namelist() if n.endswith(".so")]
        assert names == ["gac/_gac.abi3.so"], names
        elf = z.read(names[0])
        # gac's MIT licence and the compiled-in font's Bitstream Vera licence travel with it.
        licences = sorted(n.split(".dist-info/licenses/")[1] for n in z.namelist() if ".dist-info/licenses/" in n)
        assert licences == ["LICENSE", "assets/FONT-LICENSE"], licences
    # DT_NEEDED names sit in the dynamic string table; every library name there ends in ".so.N".
    needed = sorted({s.decode() for s in _sonames(elf)})
    allowed = {"libc.so.6", "libm.so.6", "libgcc_s.so.1", "libpthread.so.0", "libdl.so.2", "ld-linux-x86-64.so.2", "librt.so.1"}
    assert needed and set(needed) <= allowed, needed


def _sonames(elf: bytes):
    import re

    return re.findall(rb"\x00(lib[a-z0-9_+\-]+\.so\.[0-9]+|ld-linux[a-z0-9_\-]*\.so\.[0-9]+)\x00", elf)


SCRIPT = r"""
import json, os, pathlib, sys
import gac
out = pathlib.Path(sys.argv[1])
model = gac.TD3("Pendulum-v1", seed=0, warmup_steps=100, threads=1).learn(300)
action, _ = model.predict([0.0, 1.0, 0.0], deterministic=True)
report = gac.run(env="Pendulum-v1", algo="td3", steps=300, warmup=100, eval_every=200, eval_episodes=1,
                 threads=1, out=out, tensorboard=False)
maps = open("/proc/self/maps").read()
libs = sorted({line.split()[-1] for line in maps.splitlines() if ".so" in line.split()[-1]})
print(json.dumps({"file": gac.__file__, "step": report["step"], "action": [float(a) for a in action], "libs": libs}))
"""


def test_a_fresh_venv_without_the_toolchain_trains_and_plots(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    # The wheel's own requirement (numpy) comes from PyPI, as a user's install would get it.
    subprocess.run([str(py), "-m", "pip", "install", "-q", str(wheel)], check=True)
    # No cargo, rustc or compiler on PATH, no library path, and a HOME without ~/.cargo.
    env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path), "LANG": "C.UTF-8"}
    out = tmp_path / "run"
    proc = subprocess.run(
        [str(py), "-c", SCRIPT, str(out)], env=env, cwd=tmp_path, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["file"].startswith(str(venv)), got["file"]
    assert got["step"] == 300 and len(got["action"]) == 1
    png = (out / "curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    loaded = [pathlib.Path(p).name for p in got["libs"]]
    assert not any(n.startswith(("libfontconfig", "libfreetype")) for n in loaded), loaded
