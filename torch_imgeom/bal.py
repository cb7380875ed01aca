"""The "Bundle Adjustment in the Large" (BAL) data format and camera model.

A BAL file holds whitespace-separated tokens: ``num_cameras num_points num_observations``;
per observation ``camera_index point_index x y``; 9 values per camera (angle-axis ``w``,
translation ``t``, focal ``f``, radial ``k1``, ``k2``); 3 per point. The camera model is

    P = R(w) X + t;  p = -P / P.z;  d = 1 + k1 |p|^2 + k2 |p|^4;  predicted = f d p,

with residual ``predicted - observed`` (pixels) and cost ``0.5 * sum residual^2``, as in
Ceres's BAL example. The projection and its Jacobians are the op ``torch_imgeom.project_points_bal`` (seed
section 7 chained with the sign flip, distortion and focal length).
"""

from __future__ import annotations

import bz2
import gzip
import os
import re
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch

from . import jacobians
from .projection import project_points_bal


@dataclass(frozen=True)
class BALProblem:
    """A parsed BAL problem.

    Attributes:
        cameras: ``(C, 9)`` rows ``w (3), t (3), f, k1, k2``.
        points: ``(N, 3)`` world points.
        camera_index: ``(O,)`` int64 camera of each observation.
        point_index: ``(O,)`` int64 point of each observation.
        observations: ``(O, 2)`` observed image points, pixels.
    """

    cameras: torch.Tensor
    points: torch.Tensor
    camera_index: torch.Tensor
    point_index: torch.Tensor
    observations: torch.Tensor

    @property
    def num_cameras(self) -> int:
        """Number of cameras ``C``."""
        return self.cameras.shape[0]

    @property
    def num_points(self) -> int:
        """Number of points ``N``."""
        return self.points.shape[0]

    @property
    def num_observations(self) -> int:
        """Number of observations ``O``."""
        return self.observations.shape[0]


#: Floating dtypes ``parse_bal`` and ``load_bal`` return.
_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)

#: One token of each kind, as C reads it (``strtol``, and ``strtod`` without hex floats, nan or inf). ASCII
#: ``[0-9]`` on purpose: ``int()``/``float()`` also take ``1_000``, ``nan``, ``inf`` and non-ASCII digits.
_INT = r"[+-]?+[0-9]++"
_FLOAT = r"[+-]?+(?:[0-9]++(?:\.[0-9]*+)?+|\.[0-9]++)(?:[eE][+-]?+[0-9]++)?+"
#: Whole token lists joined by single spaces (tokens hold no whitespace), checked in one C-level match.
_INTS = re.compile(rf"{_INT}(?: {_INT})*+")
_FLOATS = re.compile(rf"{_FLOAT}(?: {_FLOAT})*+")
_TOKEN = {int: re.compile(_INT), float: re.compile(_FLOAT)}

#: ASCII characters ``str.split`` takes for whitespace and C's ``isspace`` does not.
_NOT_C_SPACE = "\x1c\x1d\x1e\x1f"
#: A token as C reads it: a run of anything but C's whitespace.
_C_TOKEN = re.compile(r"[^ \t\n\r\v\f]+")

#: Compressed formats, by their magic bytes.
_COMPRESSIONS = ((b"BZh", "bzip2", bz2.decompress), (b"\x1f\x8b", "gzip", gzip.decompress))


def _check_dtype(fn: str, dtype: object) -> torch.dtype:
    """``dtype`` if it is one of ``_FLOAT_DTYPES``, else a TypeError naming ``fn`` and what it got."""
    if isinstance(dtype, torch.dtype) and dtype in _FLOAT_DTYPES:
        return dtype
    got = str(dtype) if isinstance(dtype, torch.dtype) else f"{dtype!r} ({type(dtype).__name__})"
    raise TypeError(
        f"{fn}: argument 'dtype' must be a real floating torch.dtype "
        f"(torch.float16, torch.bfloat16, torch.float32, torch.float64), got {got}"
    )


def _tokenizer(text: str) -> Callable[[str], list[str]]:
    """How to split ``text`` into tokens, whitespace as in C (so a stray character stays in a token)."""
    if text.isascii() and not any(c in text for c in _NOT_C_SPACE):
        return str.split  # the same tokens, ~5x faster
    return _C_TOKEN.findall


#: Characters of text tokenized at a time. The token list of a whole file was its largest
#: allocation (a 2M-observation file's 9.5M tokens made about 1.3 GB of str objects and lists):
#: the text is tokenized and converted a piece at a time instead.
_PIECE_CHARS = 1 << 20
#: C's whitespace, where a piece may end: the pieces' tokens are then the text's tokens.
_C_SPACE = re.compile(r"[ \t\n\r\v\f]")


def _pieces(text: str, tokenize: Callable[[str], list[str]]) -> Iterator[list[str]]:
    """The tokens of ``text``, a list per piece of about ``_PIECE_CHARS`` characters."""
    start = 0
    while start < len(text):
        end = start + _PIECE_CHARS
        if end < len(text):
            at = _C_SPACE.search(text, end)
            end = len(text) if at is None else at.start()
        yield tokenize(text[start:end])
        start = end


_EXPONENT_FORMAT = re.compile(r"[+-]?\d*\.(\d*)[eE][+-](\d+)")


def _check_last_token(tokens: list[str], source: str) -> None:
    """A file cut inside its last number still parses (``...e+01`` cut to ``...e+0``). BAL writers
    print every number in one exponent format and end with a newline: without the newline, a last
    number with fewer fraction or exponent digits than the one before it is a truncation."""
    if len(tokens) < 2:
        return
    before, last = _EXPONENT_FORMAT.fullmatch(tokens[-2]), _EXPONENT_FORMAT.fullmatch(tokens[-1])
    if before is None:
        return  # hand-written numbers: no format to compare with
    if last is None or len(last.group(1)) < len(before.group(1)) or len(last.group(2)) < len(before.group(2)):
        raise ValueError(
            f"{source}: truncated: the file does not end with a newline and its last number {tokens[-1]!r} is "
            f"shorter than the format of the one before it ({tokens[-2]!r}): cut inside its last number?"
        )


#: Where token ``i`` of a list sits in the file (counted from 0), for the messages.
Positions = Callable[[int], int]


def _numbers(tokens: list[str], position: Positions, kind: type, source: str, what: str) -> list[Any]:
    """``kind`` (int or float) of each token; the error names the first bad one and its position."""
    if not tokens or (_INTS if kind is int else _FLOATS).fullmatch(" ".join(tokens)) is not None:
        return list(map(kind, tokens))
    token = _TOKEN[kind]
    for i, tok in enumerate(tokens):
        if token.fullmatch(tok) is None:
            at = position(i)
            if kind is float and tok.lstrip("+-").lower() in ("nan", "inf", "infinity"):
                raise ValueError(f"{source}: {what} contain non-finite values, got {tok!r} at token {at}")
            expected = "integers" if kind is int else "numbers"
            raise ValueError(
                f"{source}: {what} must be {expected}, got {tok!r} at token {at} (BAL {expected} are ASCII decimal)"
            )
    raise AssertionError("unreachable: the joined tokens did not match but every token does")


def _every(stride: int, first: int) -> Positions:
    """Tokens ``first, first + stride, ...`` of the file."""
    return lambda i: first + stride * i


def _xy_positions(first: int) -> Positions:
    """The x and y tokens of observation rows that start at token ``first``."""
    return lambda i: first + 2 + 4 * (i // 2) + i % 2


class _Section:
    """One kind of value of a BAL file (``what``: the indices, observations, ...), converted a piece
    at a time into ``values``, with the first error of each kind in file order. The kinds rank as a
    whole-file conversion checks them: a token that is not a number, then a number beyond float64
    (or int64), then one beyond ``dtype``, so the error named does not depend on the pieces."""

    def __init__(self, what: str, count: int, kind: type, dtype: torch.dtype, source: str) -> None:
        self.what, self.kind, self.dtype, self.source = what, kind, dtype, source
        self.values = torch.empty(count, dtype=torch.int64 if kind is int else dtype)
        self.filled = 0
        self.errors: list[ValueError | None] = [None, None, None]

    def add(self, tokens: list[str], position: Positions) -> None:
        """Convert the section's next ``tokens``; ``position(i)``: where ``tokens[i]`` sits in the file."""
        at, self.filled = self.filled, self.filled + len(tokens)
        try:
            numbers = _numbers(tokens, position, self.kind, self.source, self.what)
        except ValueError as exc:
            self._error(0, exc)
            return
        converted = (
            self._indices(numbers, tokens, position) if self.kind is int else self._floats(numbers, tokens, position)
        )
        if converted is not None and all(e is None for e in self.errors):
            self.values[at : self.filled] = converted

    def error(self) -> ValueError | None:
        """The error to raise for this section, if any."""
        return next((e for e in self.errors if e is not None), None)

    def _error(self, rank: int, exc: ValueError) -> None:
        if self.errors[rank] is None:
            self.errors[rank] = exc

    def _indices(self, values: list[int], tokens: list[str], position: Positions) -> torch.Tensor | None:
        try:
            return torch.tensor(values, dtype=torch.int64)
        except (ValueError, OverflowError, RuntimeError):  # torch: "Overflow when unpacking long long"
            i = next((i for i, v in enumerate(values) if not -(2**63) <= v < 2**63), None)
            if i is None:
                raise
            self._error(
                1,
                ValueError(f"{self.source}: {self.what} must fit in int64, got {tokens[i]!r} at token {position(i)}"),
            )
            return None

    def _floats(self, numbers: list[float], tokens: list[str], position: Positions) -> torch.Tensor | None:
        values = torch.tensor(numbers, dtype=torch.float64)  # parsed in float64, then converted
        bad = (~torch.isfinite(values)).nonzero()
        if bad.numel():  # a syntactically fine number beyond float64, such as 1e999
            i = int(bad[0])
            self._error(
                1,
                ValueError(
                    f"{self.source}: {self.what} contain non-finite values, got {tokens[i]!r} at token "
                    f"{position(i)} (overflows float64)"
                ),
            )
            return None
        converted = values.to(self.dtype)
        bad = (~torch.isfinite(converted)).nonzero()
        if bad.numel():
            i = int(bad[0])
            self._error(
                2,
                ValueError(
                    f"{self.source}: {self.what} do not fit in {self.dtype}, got {tokens[i]!r} at token "
                    f"{position(i)} (largest finite {torch.finfo(self.dtype).max:g})"
                ),
            )
            return None
        return converted


def parse_bal(text: str, *, source: str = "<string>", dtype: torch.dtype = torch.float64) -> BALProblem:
    """Parse the text of a BAL file.

    Counts and indices are ASCII decimal integers (``[+-]?[0-9]+``), the other values decimal
    numbers as C's ``strtod`` reads them (``-3.3265e+02``, ``1.``, ``.5``, ``7``); whitespace is C's
    (space, ``\\t \\n \\v \\f \\r``). Python-only spellings (``1_000``, ``nan``, ``inf``, ``0x10``,
    non-ASCII digits) are errors.

    Args:
        text: the whole file.
        source: name used in error messages.
        dtype: floating dtype of the returned tensors: ``torch.float16``, ``torch.bfloat16``,
            ``torch.float32`` or ``torch.float64``. Values are parsed in float64, then converted.

    Returns:
        The ``BALProblem``.

    Raises:
        TypeError: ``dtype`` is not one of the four floating dtypes (an integer dtype, a string).
        ValueError: on a malformed file, naming ``source``: bad header, a truncated file or trailing
            data, a token that is not an ASCII decimal number (naming the token and its position,
            counted from 0), indices out of range, non-finite values (``nan``, ``inf``, or values that
            overflow float64 or ``dtype``); a text without a final newline whose last number is
            written shorter than the one before it in exponent notation (``1.2345e+01`` then
            ``6.7890e+0``: a file cut inside its last number).

    Example:
        >>> from torch_imgeom.bal import parse_bal
        >>> problem = parse_bal("1 1 1\\n0 0 -1.5 2.0\\n0 0 0 0 0 0 1 0 0\\n0 0 -1\\n")
        >>> problem.num_cameras, problem.observations.tolist()
        (1, [[-1.5, 2.0]])
        >>> parse_bal("1 1 2\\n0 0 1 1\\n")
        Traceback (most recent call last):
        ...
        ValueError: <string>: truncated: header 1 1 2 needs 23 tokens, got 7 (ends in observation 1 of 2)
        >>> parse_bal("1 1 1\\n0 0 1_000.5 2\\n0 0 0 0 0 0 1 0 0\\n0 0 -1\\n")
        Traceback (most recent call last):
        ...
        ValueError: <string>: observations must be numbers, got '1_000.5' at token 5 (BAL numbers are ASCII decimal)
    """
    dtype = _check_dtype("parse_bal", dtype)
    tokenize = _tokenizer(text)
    # First pass: how many tokens, the header and the last two, so that a truncated file or
    # trailing data is named before the values are read (as a whole-file parse would).
    total, head, tail = 0, list[str](), list[str]()
    for tokens in _pieces(text, tokenize):
        total += len(tokens)
        head += tokens[: 3 - len(head)]
        tail = (tail + tokens[-2:])[-2:]
    if total < 3:
        raise ValueError(f"{source}: truncated: expected a header 'num_cameras num_points num_observations'")
    n_cam, n_pt, n_obs = _numbers(head, range(3).__getitem__, int, source, "the header counts")
    if n_cam < 1 or n_pt < 1 or n_obs < 1:
        raise ValueError(f"{source}: header counts must be positive, got {n_cam} {n_pt} {n_obs}")
    obs_end = 3 + 4 * n_obs
    cam_end = obs_end + 9 * n_cam
    expected = cam_end + 3 * n_pt
    if total < expected:
        if total < obs_end:
            where = f"observation {(total - 3) // 4} of {n_obs}"
        elif total < cam_end:
            where = f"camera {(total - obs_end) // 9} of {n_cam}"
        else:
            where = f"point {(total - cam_end) // 3} of {n_pt}"
        raise ValueError(
            f"{source}: truncated: header {n_cam} {n_pt} {n_obs} needs {expected} tokens, got {total} (ends in {where})"
        )
    if text and not text[-1].isspace():
        _check_last_token(tail, source)
    if total > expected:
        raise ValueError(
            f"{source}: {total - expected} tokens of trailing data after the {expected} that header "
            f"{n_cam} {n_pt} {n_obs} needs (wrong counts?)"
        )
    # Second pass: the values. The first error of a kind is kept, and the sections are named in
    # this order, whatever the pieces: camera indices, point indices, observations, cameras, points.
    cam_idx = _Section("camera indices", n_obs, int, dtype, source)
    pt_idx = _Section("point indices", n_obs, int, dtype, source)
    xy = _Section("observations", 2 * n_obs, float, dtype, source)
    cameras = _Section("camera parameters", 9 * n_cam, float, dtype, source)
    points = _Section("point coordinates", 3 * n_pt, float, dtype, source)
    start, pending = 0, list[str]()  # where pending[0] sits in the file; tokens of an observation row cut by a piece
    for tokens in _pieces(text, tokenize):
        tokens, pending = pending + tokens, []
        end = start + len(tokens)
        lo, hi = max(start, 3), min(end, obs_end)
        if lo < hi:  # observation rows "camera point x y", lo at a row's start
            whole = hi if hi == obs_end else lo + (hi - lo) // 4 * 4
            rows, pending = tokens[lo - start : whole - start], tokens[whole - start : hi - start]
            cam_idx.add(rows[0::4], _every(4, lo))
            pt_idx.add(rows[1::4], _every(4, lo + 1))
            del rows[0::4]  # the camera indices
            del rows[0::3]  # the point indices: x and y stay, interleaved in file order
            xy.add(rows, _xy_positions(lo))
            if pending:
                start = whole
                continue
        for section, first, last in ((cameras, obs_end, cam_end), (points, cam_end, expected)):
            lo, hi = max(start, first), min(end, last)
            if lo < hi:
                section.add(tokens[lo - start : hi - start], _every(1, lo))
        start = end
    for section in (cam_idx, pt_idx, xy, cameras, points):
        if (error := section.error()) is not None:
            raise error
    for name, idx, count in (("camera", cam_idx.values, n_cam), ("point", pt_idx.values, n_pt)):
        bad = ((idx < 0) | (idx >= count)).nonzero().flatten()
        if bad.numel():
            i = int(bad[0])
            raise ValueError(
                f"{source}: observation {i} has {name} index {int(idx[i])}, expected 0..{count - 1} "
                f"({bad.numel()} such observations)"
            )
    return BALProblem(
        cameras=cameras.values.reshape(n_cam, 9),
        points=points.values.reshape(n_pt, 3),
        camera_index=cam_idx.values,
        point_index=pt_idx.values,
        observations=xy.values.reshape(n_obs, 2),
    )


def _decompress(data: bytes, source: str) -> tuple[bytes, str | None]:
    """``data`` decompressed if its magic bytes say bzip2 or gzip, and the format's name (``None``: plain)."""
    for magic, name, decompress in _COMPRESSIONS:
        if data.startswith(magic):
            try:
                return decompress(data), name
            except (OSError, EOFError, ValueError, zlib.error) as exc:  # bad data, truncated, bad CRC
                raise ValueError(f"{source}: corrupt {name} file: {str(exc) or type(exc).__name__}") from exc
    return data, None


def _decode(data: bytes, source: str, compression: str | None) -> str:
    """``data`` as ASCII text; a ValueError names the offset (and line) of the first other byte."""
    try:
        return data.decode("ascii")
    except UnicodeDecodeError as exc:
        at = exc.start
        where = f"offset {at}" + (f" of the decompressed ({compression}) text" if compression else "")
        line = data.count(b"\n", 0, at) + 1
        raise ValueError(
            f"{source}: byte 0x{data[at]:02x} at {where}, line {line}, is not ASCII (BAL files are ASCII text)"
        ) from None


def load_bal(path: str | os.PathLike[str], *, dtype: torch.dtype = torch.float64) -> BALProblem:
    """Read a BAL file, plain or compressed with bzip2 or gzip (see ``parse_bal`` for the checks).

    The compression is told by the file's first bytes (``BZh``: bzip2, ``1f 8b``: gzip), whatever
    its name: the BAL site's ``problem-*.txt.bz2`` load as they are downloaded.

    Args:
        path: the file.
        dtype: floating dtype of the returned tensors: ``torch.float16``, ``torch.bfloat16``,
            ``torch.float32`` or ``torch.float64``.

    Returns:
        The ``BALProblem``.

    Raises:
        TypeError: ``dtype`` is not one of the four floating dtypes.
        OSError: the file cannot be read (missing, a directory, no permission).
        ValueError: naming the file: corrupt or truncated compressed data; a byte that is not
            ASCII (naming its offset, in the decompressed text for a compressed file); and every
            ``ValueError`` of ``parse_bal``.

    Example:
        >>> import bz2, pathlib, tempfile
        >>> from torch_imgeom.bal import load_bal
        >>> text = "1 1 1\\n0 0 0.5 0.5\\n0 0 0 0 0 0 1 0 0\\n0 0 -1"
        >>> with tempfile.TemporaryDirectory() as d:
        ...     path = pathlib.Path(d, "tiny.txt")
        ...     _ = path.write_text(text)
        ...     _ = pathlib.Path(d, "tiny.txt.bz2").write_bytes(bz2.compress(text.encode()))
        ...     load_bal(path).num_observations, load_bal(pathlib.Path(d, "tiny.txt.bz2")).num_observations
        (1, 1)
    """
    dtype = _check_dtype("load_bal", dtype)
    source = os.fspath(path)
    with open(path, "rb") as f:
        data, compression = _decompress(f.read(), source)
    text = _decode(data, source, compression)
    del data  # the bytes are a second copy of the text
    return parse_bal(text, source=source, dtype=dtype)


def bal_project(camera: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Predicted BAL image points: ``torch_imgeom.project_points_bal`` (differentiable).

    Args:
        camera: BAL cameras ``w, t, f, k1, k2``, shape ``(*, 9)`` (radians, world units, pixels).
        X: world points, shape ``(*, 3)``.

    Returns:
        Predicted image points in pixels, shape ``(*, 2)``.

    Example:
        >>> import torch
        >>> from torch_imgeom.bal import bal_project
        >>> camera = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0])
        >>> bal_project(camera, torch.tensor([1.0, 2.0, -4.0]))
        tensor([25., 50.])
    """
    return project_points_bal(camera, X)


def bal_project_jacobians(camera: torch.Tensor, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Predicted BAL image points and their Jacobians against the pose (``w``, ``t``).

    Args:
        camera: BAL cameras, shape ``(*, 9)``.
        X: world points, shape ``(*, 3)``.

    Returns:
        ``(predicted (*, 2), J_w (*, 2, 3), J_t (*, 2, 3))``: the first six columns of
        ``torch_imgeom.jacobians.project_points_bal``'s ``J_camera``.

    Example:
        >>> import torch
        >>> from torch_imgeom.bal import bal_project_jacobians
        >>> camera = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0])
        >>> _, _, J_t = bal_project_jacobians(camera, torch.tensor([0.0, 0.0, -4.0]))
        >>> J_t + 0.0  # -f / P.z along x and y (+ 0.0 turns -0. into 0.)
        tensor([[25.,  0.,  0.],
                [ 0., 25.,  0.]])
    """
    predicted, J_camera, _ = jacobians.project_points_bal(camera, X)
    return predicted, J_camera[..., 0:3], J_camera[..., 3:6]


def bal_cost(problem: BALProblem, cameras: torch.Tensor | None = None) -> torch.Tensor:
    """Ceres's cost ``0.5 * sum |predicted - observed|^2`` over all observations.

    Args:
        problem: the BAL problem.
        cameras: ``(C, 9)`` cameras to evaluate instead of ``problem.cameras``.

    Returns:
        The cost, a 0-dim tensor (pixels squared).

    Example:
        >>> from torch_imgeom.bal import bal_cost, parse_bal
        >>> float(bal_cost(parse_bal("1 1 1\\n0 0 3.0 4.0\\n0 0 0 0 0 0 1 0 0\\n0 0 -1")))
        12.5
    """
    cams = problem.cameras if cameras is None else cameras
    predicted = bal_project(cams[problem.camera_index], problem.points[problem.point_index])
    residual = predicted - problem.observations
    return 0.5 * (residual * residual).sum()


@dataclass(frozen=True)
class PoseBatch:
    """The observations of each camera, padded to one length: a batch of pose problems.

    Attributes:
        points: ``(C, K, 3)`` world points seen by each camera (zeros where padded).
        observations: ``(C, K, 2)`` their observed image points.
        mask: ``(C, K)`` bool, true for real observations.
        intrinsics: ``(C, 3)`` ``f, k1, k2`` of each camera.
    """

    points: torch.Tensor
    observations: torch.Tensor
    mask: torch.Tensor
    intrinsics: torch.Tensor


def pose_batch(problem: BALProblem) -> PoseBatch:
    """Group the observations by camera, for motion-only refinement of every camera at once.

    Args:
        problem: the BAL problem.

    Returns:
        The ``PoseBatch`` (``K`` is the largest number of observations of one camera).

    Example:
        >>> from torch_imgeom.bal import parse_bal, pose_batch
        >>> text = "2 1 3\\n0 0 1 1\\n1 0 2 2\\n0 0 3 3\\n" + "0 0 0 0 0 0 1 0 0\\n" * 2 + "0 0 -1"
        >>> pose_batch(parse_bal(text)).mask.tolist()
        [[True, True], [True, False]]
    """
    C = problem.num_cameras
    order = torch.argsort(problem.camera_index, stable=True)
    cams = problem.camera_index[order]
    counts = torch.bincount(cams, minlength=C)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(cams.numel()) - starts[cams]
    K = int(counts.max())
    dtype = problem.points.dtype
    points = torch.zeros(C, K, 3, dtype=dtype)
    observations = torch.zeros(C, K, 2, dtype=dtype)
    mask = torch.zeros(C, K, dtype=torch.bool)
    points[cams, slot] = problem.points[problem.point_index[order]]
    observations[cams, slot] = problem.observations[order]
    mask[cams, slot] = True
    return PoseBatch(points=points, observations=observations, mask=mask, intrinsics=problem.cameras[:, 6:9].clone())
