"""The batch-shape broadcasting used by every op agrees with torch's rules."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_imgeom._checks import broadcast_batch

shapes = st.lists(st.integers(min_value=0, max_value=3), min_size=0, max_size=4).map(tuple)


@settings(deadline=None)  # torch.broadcast_shapes imports sympy on its first call
@given(st.lists(shapes, min_size=1, max_size=4))
def test_broadcast_batch_matches_torch(batches):
    named = {f"x{i}": s for i, s in enumerate(batches)}
    try:
        expected = torch.broadcast_shapes(*batches)
    except RuntimeError:
        with pytest.raises(ValueError, match="batch shapes do not broadcast"):
            broadcast_batch("op", named)
    else:
        assert broadcast_batch("op", named) == expected
