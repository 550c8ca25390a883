"""Seeds derive from (experiment seed, purpose) and are stable across processes."""

import subprocess
import sys

from alwork.seeding import derive_seed, numpy_rng


def test_purposes_give_independent_but_reproducible_streams():
    assert derive_seed(0, "scene", 1) == derive_seed(0, "scene", 1)
    assert derive_seed(0, "scene", 1) != derive_seed(0, "scene", 2)
    assert derive_seed(0, "scene", 1) != derive_seed(1, "scene", 1)
    a = numpy_rng(5, "mc", 3).random(4)
    b = numpy_rng(5, "mc", 3).random(4)
    assert (a == b).all()


def test_seed_is_the_same_in_a_fresh_interpreter():
    # hash() is salted per process; derive_seed must not be.
    code = "from alwork.seeding import derive_seed; print(derive_seed(7, 'round', 2))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert int(out.stdout) == derive_seed(7, "round", 2)
    assert 0 <= derive_seed(7, "round", 2) < 2**63
