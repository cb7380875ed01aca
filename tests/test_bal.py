"""The BAL loader, camera model, and poses-only refinement against Ceres's reference costs."""

import bz2
import gzip
import hashlib
import pathlib
import re
import sys

import pytest
import torch

from torch_imgeom.bal import bal_cost, bal_project, bal_project_jacobians, load_bal, parse_bal, pose_batch

DATA = pathlib.Path(__file__).resolve().parents[1] / "examples" / "data"
sys.path.insert(0, str(DATA.parent))

from bal_pose_refinement import refine_bal_poses  # noqa: E402

# From examples/data/README.md (Ceres 2.2.0): file -> (sha256, initial cost, poses-only converged cost).
REFERENCE = {
    "problem-49-7776-pre.txt": (
        "96ca2845519d89d0727953d983427ab38a42c54991cd4d73e46a4221da3c61b4",
        8.509124607e05,
        1.899117890e05,
    ),
    "bal-ladybug-problem-49-7776-pre-shrink-1800.txt": (
        "8e98e29a9eee9ff0b85e733821620490448a16dd04f57f7323ab4f4ba1e4653c",
        2.345197986e05,
        2.736155787e04,
    ),
    "dubrovnik-3-7-pre.txt": (
        "e16143478ff45b9e2dd151b2b153fa494455c2355a8381f68169ffa0f9be3fbc",
        2.764219984e03,
        1.313703322e02,
    ),
}

TINY = "2 2 3\n0 0 1.0 2.0\n1 0 3.0 4.0\n1 1 5.0 6.0\n" + "0.1 0 0 0 0 0 500 0 0\n" * 2 + "0 0 -5\n1 1 -6\n"


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_shipped_files_are_intact_and_initial_cost_matches_readme(name):
    sha, initial, _ = REFERENCE[name]
    path = DATA / name
    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha
    assert sha in (DATA / "README.md").read_text()
    cost = float(bal_cost(load_bal(path)))
    assert abs(cost / initial - 1.0) < 1e-9


@pytest.mark.parametrize("name", ["dubrovnik-3-7-pre.txt", "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"])
def test_poses_only_refinement_reaches_ceres_cost(name):
    _, initial, converged = REFERENCE[name]
    problem, _, result, _ = refine_bal_poses(DATA / name)
    assert result.converged.all(), result.status_names()
    assert abs(float(result.initial_cost.sum()) / initial - 1.0) < 1e-9
    assert abs(float(result.final_cost.sum()) / converged - 1.0) < 1e-6
    # The per-camera costs add up to the cost of the refined cameras over all observations.
    cameras = torch.cat([result.x, problem.cameras[:, 6:]], dim=-1)
    torch.testing.assert_close(bal_cost(problem, cameras), result.final_cost.sum(), atol=0, rtol=1e-12)


def test_parse_small_file_and_pose_batch():
    problem = parse_bal(TINY)
    assert (problem.num_cameras, problem.num_points, problem.num_observations) == (2, 2, 3)
    assert problem.camera_index.tolist() == [0, 1, 1] and problem.point_index.tolist() == [0, 0, 1]
    assert problem.cameras.dtype == torch.float64 and problem.camera_index.dtype == torch.int64
    batch = pose_batch(problem)
    assert batch.mask.tolist() == [[True, False], [True, True]]
    assert batch.points[1].tolist() == [[0.0, 0.0, -5.0], [1.0, 1.0, -6.0]]
    assert batch.observations[1].tolist() == [[3.0, 4.0], [5.0, 6.0]]
    assert batch.intrinsics.tolist() == [[500.0, 0.0, 0.0]] * 2
    assert parse_bal(TINY, dtype=torch.float32).points.dtype == torch.float32


def test_blank_lines_and_missing_final_newline_are_fine():
    spaced = TINY.replace("\n0.1", "\n\n0.1", 1).replace("\n0 0 -5", "\n\n0 0 -5").rstrip("\n")
    a, b = parse_bal(TINY), parse_bal(spaced)
    assert torch.equal(a.cameras, b.cameras) and torch.equal(a.points, b.points)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"truncated: expected a header"),
        ("2 2\n", r"truncated: expected a header"),
        ("2 x 3\n", r"the header counts must be integers, got 'x' at token 1"),
        ("0 2 3\n", r"header counts must be positive, got 0 2 3"),
        (TINY.rstrip().rsplit(" ", 1)[0], r"truncated: header 2 2 3 needs 39 tokens, got 38 \(ends in point 1 of 2\)"),
        ("2 2 3\n0 0 1.0 2.0\n1 0", r"needs 39 tokens, got 9 \(ends in observation 1 of 3\)"),
        (TINY + "7 8 9\n", r"3 tokens of trailing data after the 39 that header 2 2 3 needs"),
        (TINY.replace("1 1 5.0", "2 1 5.0"), r"observation 2 has camera index 2, expected 0..1"),
        (TINY.replace("1 1 5.0", "1 -1 5.0"), r"observation 2 has point index -1, expected 0..1"),
        (TINY.replace("1 0 3.0", "1.5 0 3.0"), r"camera indices must be integers, got '1.5' at token 7"),
        (TINY.replace("3.0 4.0", "3.0 abc"), r"observations must be numbers, got 'abc' at token 10"),
        (TINY.replace("500", "nan", 1), r"camera parameters contain non-finite values"),
    ],
)
def test_malformed_files_are_rejected_clearly(text, match):
    with pytest.raises(ValueError, match=match):
        parse_bal(text)


def test_load_names_the_file(tmp_path):
    path = tmp_path / "broken.txt"
    path.write_text("1 1 1\n0 3 1 1\n0 0 0 0 0 0 1 0 0\n0 0 -1\n")
    with pytest.raises(ValueError, match=r"broken.txt: observation 0 has point index 3, expected 0..0"):
        load_bal(path)


def test_camera_model_and_jacobians_match_autograd():
    problem = load_bal(DATA / "dubrovnik-3-7-pre.txt")
    cameras = problem.cameras[problem.camera_index]
    X = problem.points[problem.point_index]
    predicted, J_w, J_t = bal_project_jacobians(cameras, X)
    torch.testing.assert_close(predicted, bal_project(cameras, X), atol=1e-12, rtol=0)
    # The model written out, independently of the library: P = R X + t, p = -P/P.z, f d p.
    w1, w2, w3 = cameras[:, 0], cameras[:, 1], cameras[:, 2]
    zero = torch.zeros_like(w1)
    K = torch.stack([zero, -w3, w2, w3, zero, -w1, -w2, w1, zero], -1).reshape(-1, 3, 3)
    R = torch.linalg.matrix_exp(K)
    P = (R @ X.unsqueeze(-1)).squeeze(-1) + cameras[:, 3:6]
    p = -P[:, :2] / P[:, 2:]
    r2 = (p * p).sum(-1, keepdim=True)
    expected = cameras[:, 6:7] * (1 + cameras[:, 7:8] * r2 + cameras[:, 8:9] * r2 * r2) * p
    torch.testing.assert_close(predicted, expected, atol=1e-9, rtol=1e-12)

    def one(pose, intrinsics, point):
        return bal_project(torch.cat([pose, intrinsics]), point)

    J = torch.func.vmap(torch.func.jacrev(one))(cameras[:, :6], cameras[:, 6:], X)
    torch.testing.assert_close(torch.cat([J_w, J_t], -1), J, atol=1e-9, rtol=1e-12)


def test_bal_project_validates():
    with pytest.raises(
        ValueError, match=r"project_points_bal: argument 'camera' must have shape \(\*, 9\), got \(8,\)"
    ):
        bal_project(torch.zeros(8), torch.zeros(3))


# --- Compressed files, undecodable bytes, dtypes, number syntax ---------------------------------------------------

LADYBUG = "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"
FIELDS = ("cameras", "points", "camera_index", "point_index", "observations")
COMPRESS = {"bzip2": bz2.compress, "gzip": gzip.compress}


def assert_same_problem(a, b):
    for field in FIELDS:
        x, y = getattr(a, field), getattr(b, field)
        assert x.dtype == y.dtype and torch.equal(x, y), field


@pytest.mark.parametrize(
    ("compression", "name"),
    [
        ("bzip2", LADYBUG + ".bz2"),
        ("gzip", LADYBUG + ".gz"),
        # Told by the magic bytes, not the name.
        ("bzip2", "ladybug.txt"),
        ("gzip", "ladybug.bz2"),
    ],
)
def test_compressed_file_loads_like_the_plain_one(tmp_path, compression, name):
    plain = DATA / LADYBUG
    path = tmp_path / name
    path.write_bytes(COMPRESS[compression](plain.read_bytes()))
    assert_same_problem(load_bal(path), load_bal(plain))
    assert_same_problem(load_bal(path, dtype=torch.float32), load_bal(plain, dtype=torch.float32))


def test_plain_file_named_like_a_compressed_one_loads_as_text(tmp_path):
    path = tmp_path / "tiny.txt.bz2"
    path.write_text(TINY)
    assert_same_problem(load_bal(path), parse_bal(TINY))


@pytest.mark.parametrize("compression", sorted(COMPRESS))
@pytest.mark.parametrize("damage", ["truncated", "flipped", "magic only"])
def test_corrupt_compressed_file_is_a_value_error_naming_it(tmp_path, compression, damage):
    data = COMPRESS[compression](TINY.encode() * 50)
    if damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "flipped":
        data = data[:20] + bytes(b ^ 0xFF for b in data[20:40]) + data[40:]
    else:
        data = data[:3] if compression == "bzip2" else data[:2]
    path = tmp_path / "broken.txt.bz2"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=rf"broken\.txt\.bz2: corrupt {compression} file: ") as info:
        load_bal(path)
    assert not isinstance(info.value, OSError | EOFError)


@pytest.mark.parametrize("compression", [None, *sorted(COMPRESS)])
def test_undecodable_byte_names_the_file_and_offset(tmp_path, compression):
    offset = TINY.index("3.0 4.0") + 2  # in the third line
    data = TINY.encode()[:offset] + b"\xe9" + TINY.encode()[offset:]
    path = tmp_path / "latin1.txt"
    path.write_bytes(data if compression is None else COMPRESS[compression](data))
    where = f"offset {offset}" + ("" if compression is None else f" of the decompressed \\({compression}\\) text")
    with pytest.raises(ValueError, match=rf"latin1\.txt: byte 0xe9 at {where}, line 3, is not ASCII"):
        load_bal(path)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_floating_dtypes_are_accepted(tmp_path, dtype):
    path = tmp_path / "tiny.txt"
    path.write_text(TINY)
    for problem in (parse_bal(TINY, dtype=dtype), load_bal(path, dtype=dtype)):
        assert problem.cameras.dtype == problem.points.dtype == problem.observations.dtype == dtype
        assert problem.camera_index.dtype == problem.point_index.dtype == torch.int64


@pytest.mark.parametrize(
    ("dtype", "got"),
    [
        (torch.int64, "torch.int64"),
        (torch.int32, "torch.int32"),
        (torch.bool, "torch.bool"),
        (torch.complex128, "torch.complex128"),
        (torch.float8_e4m3fn, "torch.float8_e4m3fn"),
        ("float64", "'float64' (str)"),
        (float, "<class 'float'> (type)"),
        (None, "None (NoneType)"),
    ],
)
def test_non_floating_dtype_is_a_type_error(tmp_path, dtype, got):
    expected = r"argument 'dtype' must be a real floating torch\.dtype \(.*\), got " + re.escape(got) + "$"
    with pytest.raises(TypeError, match="parse_bal: " + expected):
        parse_bal(TINY, dtype=dtype)
    # Checked before the file is opened: no FileNotFoundError.
    with pytest.raises(TypeError, match="load_bal: " + expected):
        load_bal(tmp_path / "missing.txt", dtype=dtype)


# Token positions in TINY, by what the token is, and the name the messages give it.
SLOTS = {
    0: "the header counts",
    7: "camera indices",
    8: "point indices",
    10: "observations",
    15: "camera parameters",
    38: "point coordinates",
}


def with_token(position, token):
    tokens = TINY.split()
    tokens[position] = token
    return "\n".join(tokens) + "\n"


@pytest.mark.parametrize(
    "token",
    [
        # Python's int() or float() take all of these; C's strtol/strtod, and the BAL format, do not.
        "1_000.5",
        "0_0",
        "+1_0",
        "1e1_0",
        "nan",
        "-nan",
        "NaN",
        "inf",
        "+inf",
        "infinity",
        "-Infinity",
        "\u0661\u0662",  # Arabic-Indic digits 12
        "\uff11\uff12",  # fullwidth digits 12
        "1\u0662.5",
        # Rejected by Python too (strtod takes the hex float): no quiet acceptance either way.
        "0x10",
        "0x1p3",
        "1.5j",
        "--1",
        "1..5",
        "1e",
        ".",
        "e5",
        "1.5.2",
    ],
)
@pytest.mark.parametrize("position", sorted(SLOTS))
def test_python_only_number_syntax_is_rejected(position, token):
    if position in (0, 7, 8):
        problem = "must be integers"
    elif token.lstrip("+-").lower() in ("nan", "inf", "infinity"):
        problem = "contain non-finite values"  # as before this syntax check
    else:
        problem = "must be numbers"
    message = rf"bad\.txt: {SLOTS[position]} {problem}, got {re.escape(repr(token))} at token {position}\b"
    with pytest.raises(ValueError, match=message):
        parse_bal(with_token(position, token), source="bad.txt")


def test_load_names_the_file_and_the_bad_token(tmp_path):
    path = tmp_path / "underscore.txt"
    path.write_text(with_token(10, "4_0"))
    with pytest.raises(
        ValueError, match=r"underscore\.txt: observations must be numbers, got '4_0' at token 10 \(BAL numbers are"
    ):
        load_bal(path)


@pytest.mark.parametrize(
    ("token", "value"),
    [
        ("-3.326500e+02", -332.65),
        ("1.", 1.0),
        (".5", 0.5),
        ("+2E-3", 0.002),
        ("7", 7.0),
        ("-0", 0.0),
        ("1.e2", 100.0),
        ("-.25E+1", -2.5),
        ("0005.50", 5.5),
    ],
)
def test_valid_float_forms_parse(token, value):
    problem = parse_bal(with_token(38, token))
    assert problem.points[1, 2].item() == value
    assert parse_bal(with_token(10, token)).observations[1, 1].item() == value
    assert parse_bal(with_token(15, token)).cameras[0, 0].item() == value


@pytest.mark.parametrize(("token", "value"), [("1", 1), ("+1", 1), ("01", 1), ("-0", 0)])
def test_valid_integer_forms_parse(token, value):
    assert parse_bal(with_token(7, token)).camera_index[1].item() == value


def test_c_whitespace_separates_and_other_whitespace_does_not():
    for space in (" ", "\t", "\n", "\r\n", "\v", "\f", " \t\r\n\v\f "):
        assert_same_problem(parse_bal(space.join(TINY.split()) + space), parse_bal(TINY))
    # str.split() also splits at these; C's isspace() does not, so they stay in (and spoil) a token.
    for char in ("\x1c", "\x1f", "\u00a0", "\u2003", "\u3000"):
        with pytest.raises(ValueError, match=rf"point coordinates must be numbers, got {re.escape(repr('-6' + char))}"):
            parse_bal(TINY.rstrip("\n") + char)


@pytest.mark.parametrize(
    ("position", "token", "dtype", "match"),
    [
        (
            7,
            "99999999999999999999",
            torch.float64,
            r"camera indices must fit in int64, got '99999999999999999999' at token 7",
        ),
        (
            10,
            "1e999",
            torch.float64,
            r"observations contain non-finite values, got '1e999' at token 10 \(overflows float64\)",
        ),
        (38, "-1e400", torch.float64, r"point coordinates contain non-finite values, got '-1e400' at token 38"),
        (
            20,
            "70000",
            torch.float16,
            r"camera parameters do not fit in torch.float16, got '70000' at token 20 \(largest finite 65504\)",
        ),
    ],
)
def test_out_of_range_numbers_are_named(position, token, dtype, match):
    with pytest.raises(ValueError, match=match):
        parse_bal(with_token(position, token), dtype=dtype)


def _outcome(text, dtype=torch.float64):
    try:
        problem = parse_bal(text, source="t.txt", dtype=dtype)
    except ValueError as exc:
        return str(exc)
    return [getattr(problem, k) for k in ("cameras", "points", "camera_index", "point_index", "observations")]


# Every token slot spoiled each way, two errors at once (which one is named must not depend on
# where a piece ends), blank runs and a missing final newline.
PIECE_CASES = [
    (TINY, torch.float64),
    (TINY.replace("\n", "\n\n  \n").rstrip("\n"), torch.float64),
    (TINY.replace("1 1 5.0", "1 -1 5.0").replace("0 0 1.0", "9 0 1.0"), torch.float64),
    # a bad observation early and a bad camera index late: the indices are named first
    (TINY.replace("1.0 2.0", "1.0 x").replace("1 1 5.0", "1.5 1 5.0"), torch.float64),
    # beyond float16 early, not a number late: the syntax error is named
    (with_token(15, "70000").replace(" -6\n", " -6q\n"), torch.float16),
    # beyond float16 early, beyond float64 late: the float64 overflow is named
    (with_token(15, "70000").rstrip("\n") + "e999\n", torch.float16),
    *(
        (with_token(position, token), dtype)
        for position in range(39)
        for token, dtype in (
            ("x", torch.float64),
            ("1.5", torch.float64),
            ("1e999", torch.float64),
            ("70000", torch.float16),
            ("99999999999999999999", torch.float64),
        )
    ),
]


@pytest.mark.parametrize("piece", [1, 2, 5, 13])
def test_a_text_parses_piece_by_piece_as_it_does_whole(monkeypatch, piece):
    whole = [_outcome(text, dtype) for text, dtype in PIECE_CASES]
    assert sum(isinstance(w, str) for w in whole) >= 100  # most spoiled ones fail, each its own way
    monkeypatch.setattr("torch_imgeom.bal._PIECE_CHARS", piece)
    for (text, dtype), expected in zip(PIECE_CASES, whole, strict=True):
        got = _outcome(text, dtype)
        if isinstance(expected, str):
            assert got == expected, text
        else:
            assert not isinstance(got, str) and all(map(torch.equal, got, expected)), text
