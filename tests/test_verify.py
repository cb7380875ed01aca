"""`python -m torch_imgeom.verify` (what `make demo` starts with) passes on every backend."""

import pytest

from torch_imgeom import has_cpp_extension, verify
from torch_imgeom._op import REGISTRY as OPS
from torch_imgeom._op import registry


@pytest.mark.heavy
@pytest.mark.parametrize("op", [op.name for op in registry()])
def test_verify_table_has_a_passing_row_per_op_and_backend(op, capsys):
    """`python -m torch_imgeom.verify` op by op (the whole table is 100 s on one worker): a passing
    row for each backend the op runs on."""
    assert verify.main(["--op", op]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.endswith(" yes") or line.endswith(" NO")]
    assert rows and all(line.endswith(" yes") for line in rows)
    backends = {"torch", "cpp"} if has_cpp_extension() and OPS[op].cpp else {"torch"}
    assert {line.split()[0] for line in rows} == backends
    assert all(line.split()[1] == op for line in rows)
    assert "all rows pass" in out


def test_verify_says_when_kornia_is_not_there(monkeypatch, capsys):
    """Without kornia its column is '-' and the table says why (it once showed '-' silently)."""
    monkeypatch.setattr(verify, "_kornia_available", lambda: False)
    assert verify.main(["--backend", "torch", "--op", "rotate_angle_axis"]) == 0
    assert "kornia is not installed" in capsys.readouterr().out


def test_verify_fails_rows_that_break_their_bounds(monkeypatch, capsys):
    # The table must be able to say NO: with an impossible bound every row fails.
    monkeypatch.setattr(verify, "FD_BOUND", -1.0)
    assert verify.main(["--backend", "torch", "--op", "sinc"]) == 1
    assert "rows FAIL" in capsys.readouterr().out


def test_verify_cpp_without_extension_is_an_error(monkeypatch, capsys):
    monkeypatch.setattr(verify, "has_cpp_extension", lambda: False)
    assert verify.main(["--backend", "cpp"]) == 2
    assert "not available" in capsys.readouterr().err


@pytest.mark.skipif(not has_cpp_extension(), reason="needs the C++ extension")
@pytest.mark.parametrize("name", ["sinc", "affine_transform"])
def test_a_row_measured_with_the_other_backend_s_references_is_the_row_measured_afresh(name):
    """main computes what the reference gives on an edge (jacrev, compositions) once for both
    backends: the reference does not depend on the backend, so the cpp row with the torch row's
    references equals the cpp row measured from nothing."""
    op = OPS[name]
    edge = verify.rows_of(op)[-1]
    shared: dict = {}
    verify.measure("torch", op, edge, shared)
    assert set(shared) == {"jacrev", "compositions"} and shared["compositions"]
    assert verify.measure("cpp", op, edge, shared) == verify.measure("cpp", op, edge)
