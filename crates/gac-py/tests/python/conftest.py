import os
import pathlib
import signal

import pytest

# Two cores in CI: products on one thread keep the suite's timing predictable (results do not
# depend on the thread count).
FAST = dict(threads=1)


@pytest.fixture(autouse=True)
def python_sigint_handler():
    """Python's own SIGINT handler for every test, whatever this process inherited.

    A shell without job control starts background commands with SIGINT ignored, and Python then
    keeps it ignored; gac's Ctrl-C guard rightly leaves an ignored SIGINT alone, so the Ctrl-C
    tests would wait for a press that never arrives.
    """
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.fixture
def tmp(tmp_path: pathlib.Path) -> pathlib.Path:
    return tmp_path


def example_binary() -> pathlib.Path | None:
    """The example's binary (`cargo run --release --example hopper`), if CI says where it is."""
    path = os.environ.get("GAC_EXAMPLE_BIN")
    if not path:
        return None
    p = pathlib.Path(path)
    # Set but missing is a broken CI step, not a reason to skip.
    assert p.is_file(), f"GAC_EXAMPLE_BIN={path} does not exist"
    return p
