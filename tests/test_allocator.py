"""glibc malloc tuning (seetrek_torch.runtime.allocator)."""

import platform

import pytest

from seetrek_torch.runtime.allocator import ARENAS_ENV, limit_malloc_arenas, release_free_memory
from seetrek_torch.errors import InputError

GLIBC = platform.libc_ver()[0] == "glibc"


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_arena_cap_is_set_on_glibc(monkeypatch):
    monkeypatch.delenv(ARENAS_ENV, raising=False)
    assert limit_malloc_arenas() is True
    release_free_memory()  # must not fail, whatever the heap holds


def test_zero_leaves_malloc_alone(monkeypatch):
    monkeypatch.setenv(ARENAS_ENV, "0")
    assert limit_malloc_arenas() is False
    release_free_memory()


@pytest.mark.parametrize("text", ["two", "-1", "1.5"])
def test_bad_setting_names_the_variable(monkeypatch, text):
    monkeypatch.setenv(ARENAS_ENV, text)
    with pytest.raises(InputError, match=ARENAS_ENV):
        limit_malloc_arenas()
