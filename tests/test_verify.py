"""`python -m torch_imgeom.verify` (what `make demo` starts with) passes on every backend."""

from torch_imgeom import verify
from torch_imgeom._op import registry


def test_verify_table_has_a_passing_row_per_op_and_backend(capsys):
    assert verify.main([]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.endswith(" yes") or line.endswith(" NO")]
    assert rows and all(line.endswith(" yes") for line in rows)
    for op in registry():
        assert any(f" {op.name} " in line for line in rows), op.name
    assert "all rows pass" in out


def test_verify_fails_rows_that_break_their_bounds(monkeypatch, capsys):
    # The table must be able to say NO: with an impossible bound every row fails.
    monkeypatch.setattr(verify, "FD_BOUND", -1.0)
    assert verify.main(["--backend", "torch", "--op", "sinc"]) == 1
    assert "rows FAIL" in capsys.readouterr().out


def test_verify_cpp_without_extension_is_an_error(monkeypatch, capsys):
    monkeypatch.setattr(verify, "has_cpp_extension", lambda: False)
    assert verify.main(["--backend", "cpp"]) == 2
    assert "not available" in capsys.readouterr().err
