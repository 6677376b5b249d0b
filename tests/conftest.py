"""Fixtures shared by several test modules."""
from pathlib import Path
from typing import Callable

import pytest
import torch

from fitter.synthetic.category_suite import find_data_dir


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module: its tensors are tiny, and on a shared, oversubscribed CPU one thread is
    several times faster than two."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The third-party data folder (``../shared/data`` beside the checkout, or ``$CMFIT_SHARED_DATA``:
    :func:`fitter.synthetic.category_suite.find_data_dir`); a test that asks for it is skipped where it is absent (it is
    not part of a clone)."""
    data = find_data_dir()
    if data is None:
        pytest.skip("third-party data absent (../shared/data or $CMFIT_SHARED_DATA; not part of a clone)")
    return data


@pytest.fixture(scope="session")
def need_data(shared_data: Path) -> Callable[..., Path]:
    """``need_data("templates", "bird.obj")``: that path inside :func:`shared_data`, or a skip when it is absent."""

    def need(*parts: str) -> Path:
        path = shared_data.joinpath(*parts)
        if not path.exists():
            pytest.skip(f"third-party data absent: {path}")
        return path

    return need
