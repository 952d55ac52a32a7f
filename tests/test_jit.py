"""surfkf.jit.compiled: cached compiled loops, and a working loop where nothing can be cached."""

import numba

from surfkf.jit import compiled


def _add_one(x):
    return x + 1


def test_compiled_loop_runs():
    assert compiled(_add_one)(1) == 2


def test_no_writable_cache_directory_gives_an_uncached_loop_not_an_import_error(monkeypatch):
    real = numba.njit
    calls = []

    def njit(*args, cache=False, **kwargs):  # numba's behaviour where no cache locator is writable
        calls.append(cache)
        if cache:
            raise RuntimeError("cannot cache function '_add_one': no locator available for file 'x.py'")
        return real(*args, **kwargs)

    monkeypatch.setattr(numba, "njit", njit)
    f = compiled(_add_one)
    assert calls == [True, False] and f(41) == 42
