"""The cache of compiled programs: keys follow what changes a program, entries load back
to the same numbers, a broken entry is compiled again, and the cache can be turned off."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxphal as jp
from jaxphal import cache


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXPHAL_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(cache, "_MEMORY", {})
    return tmp_path / "cache"


def _square(x):
    return jnp.sum(x**2) * jnp.ones(3)


def test_key_follows_name_static_shapes_and_dtypes():
    x = jnp.ones(4)
    base = cache.key("f", (x,), static=("a",))
    assert cache.key("f", (jnp.zeros(4),), static=("a",)) == base  # values do not matter
    assert cache.key("g", (x,), static=("a",)) != base
    assert cache.key("f", (x,), static=("b",)) != base
    assert cache.key("f", (jnp.ones(5),), static=("a",)) != base
    assert cache.key("f", (jnp.ones(4, jnp.float32),), static=("a",)) != base
    opts = jp.load_config("flexion").options
    assert cache.key("f", (x,), opts) != cache.key("f", (x,), dataclasses.replace(opts, rtol=1e-7))


def test_entry_round_trip_and_broken_entry(fresh):
    x = jnp.arange(3.0)
    timings = {}
    exe = cache.compiled("square", jax.jit(_square), (x,), timings=timings)
    assert timings["source"] == "compiled" and len(list(fresh.glob("square-*.jaxexe"))) == 1
    cache._MEMORY.clear()  # as a new process would: load from disk
    timings = {}
    again = cache.compiled("square", jax.jit(_square), (x,), timings=timings)
    assert timings["source"] == "disk"
    np.testing.assert_array_equal(again(x + 1), exe(x + 1))
    entry = next(fresh.glob("square-*.jaxexe"))
    entry.write_bytes(b"not an executable")
    cache._MEMORY.clear()
    timings = {}
    third = cache.compiled("square", jax.jit(_square), (x,), timings=timings)
    assert timings["source"] == "compiled"  # the broken entry was replaced
    np.testing.assert_array_equal(third(x), exe(x))
    assert next(fresh.glob("square-*.jaxexe")).stat().st_size > 1000


def test_program_with_a_host_callback_stays_in_memory(fresh):
    def noisy(x):
        jax.debug.callback(lambda v: None, x)
        return x * 2

    timings = {}
    exe = cache.compiled("noisy", jax.jit(noisy), (jnp.ones(2),), timings=timings)
    assert timings["source"] == "compiled" and not list(fresh.glob("noisy-*"))
    np.testing.assert_array_equal(exe(jnp.ones(2)), 2 * np.ones(2))


def test_off_writes_nothing(fresh, monkeypatch):
    monkeypatch.setenv("JAXPHAL_CACHE_DIR", "off")
    assert cache.cache_dir() is None
    cache.compiled("square", jax.jit(_square), (jnp.ones(2),))
    assert not fresh.exists()


def test_simulate_from_the_cache_matches_the_traced_solve():
    cfg = jp.load_config("flexion_fast", {"sim.t_end": 1.0})
    cached = jp.simulate(cfg)
    traced = jax.jit(lambda p: jp.simulate(jp.Config(p, cfg.options)))(cfg.params)
    np.testing.assert_array_equal(cached.real_tip, traced.real_tip)
    assert cached.stats.num_steps == traced.stats.num_steps
