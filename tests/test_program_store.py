"""lightfit.program_store: traced programs kept on disk, so that a later process skips tracing.

A "later process" is simulated in-process: `program_store.use` forgets every program this process holds and
``jax.clear_caches`` every trace, so a call is served only by what the folder holds. Whether the function
was traced again is read from JAX's own trace events (``fun_name``), and from a counter the function's Python
body increments (the body runs only when it is traced)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lightfit import compiler, program_store
from lightfit.capture.atomic import file_mode

TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
traced_bodies = {"count": 0}


class Scaled(eqx.Module):
    """A small module with a static field, as lightfit's inputs and outputs are."""

    values: jax.Array
    label: str = eqx.field(static=True)


@compiler.jit(static_argnames=("power",))
def powered(scaled: Scaled, offset, power: int) -> Scaled:
    traced_bodies["count"] += 1
    return Scaled(scaled.values ** power + offset, label=f"{scaled.label}^{power}")


@compiler.jit
def with_callback(x):
    jax.debug.callback(lambda v: None, x)  # an effect: jax.export refuses it
    return x * 2.0


@pytest.fixture
def store(tmp_path):
    folder = program_store.use(tmp_path / "programs")
    yield folder
    program_store.use(None)


def _later_process(folder):
    """Forget this process's programs and traces: what follows is served by the folder alone."""
    program_store.use(folder)
    jax.clear_caches()


traced_names: list = []  # fun_name of every trace JAX reports
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: traced_names.append(kw.get("fun_name")) if event == TRACE_EVENT else None)


def test_a_stored_program_serves_a_later_call_without_tracing(store):
    scaled = Scaled(jnp.linspace(0.5, 2.0, 5, dtype=jnp.float32), "x")
    first = powered(scaled, 1.0, power=3)
    (path,) = store.iterdir()
    assert path.stat().st_mode & 0o777 == file_mode()  # the umask's, as any file the command writes
    _later_process(store)
    before, traced_names[:] = traced_bodies["count"], []
    again = powered(scaled, 1.0, power=3)
    assert traced_bodies["count"] == before, "the body was traced again"
    assert "powered" not in traced_names and "stored_powered" in traced_names, traced_names
    assert isinstance(again, Scaled) and again.label == "x^3"  # the output's structure and static fields
    np.testing.assert_array_equal(np.asarray(again.values), np.asarray(first.values))
    np.testing.assert_allclose(np.asarray(first.values), np.linspace(0.5, 2.0, 5) ** 3 + 1.0, rtol=1e-6)


def test_what_tracing_depends_on_keys_the_program(store):
    """Another static argument, shape, dtype, static field of an input or weak type is another program."""
    scaled = Scaled(jnp.ones(4, jnp.float32), "x")
    powered(scaled, 1.0, power=2)
    powered(scaled, 1.0, power=3)
    powered(Scaled(jnp.ones(5, jnp.float32), "x"), 1.0, power=2)
    powered(Scaled(jnp.ones(4, jnp.int32), "x"), 1.0, power=2)
    powered(Scaled(jnp.ones(4, jnp.float32), "y"), 1.0, power=2)
    powered(scaled, jnp.float32(1.0), power=2)  # strong float32, where 1.0 is weakly typed
    assert len(list(store.iterdir())) == 6
    powered(scaled, 2.0, power=2)  # only a value changed: the first program
    assert len(list(store.iterdir())) == 6


def test_an_unreadable_file_is_replaced(store):
    scaled = Scaled(jnp.arange(3.0, dtype=jnp.float32), "x")
    expected = np.asarray(powered(scaled, 0.5, power=2).values)
    (path,) = store.iterdir()
    path.write_bytes(b"not a program")
    _later_process(store)
    np.testing.assert_array_equal(np.asarray(powered(scaled, 0.5, power=2).values), expected)
    assert path.stat().st_size > 100  # written again


def test_calls_the_store_cannot_serve_run_as_usual(store):
    """A program with an effect, a static argument that does not pickle and a call inside a user's jit are
    traced as usual, with the right result and nothing stored."""
    np.testing.assert_allclose(np.asarray(with_callback(jnp.arange(3.0))), [0.0, 2.0, 4.0])

    @compiler.jit(static_argnames=("fn",))
    def applied(x, fn):
        return fn(x)

    np.testing.assert_allclose(np.asarray(applied(jnp.arange(3.0), fn=lambda v: v + 1)), [1.0, 2.0, 3.0])
    scaled = Scaled(jnp.ones(2, jnp.float32), "x")
    inner = jax.jit(lambda s: powered(s, 1.0, power=2).values)(scaled)
    np.testing.assert_allclose(np.asarray(inner), [2.0, 2.0])
    assert list(store.iterdir()) == []


def test_the_store_is_off_unless_turned_on(tmp_path):
    assert program_store.folder() is None
    powered(Scaled(jnp.ones(2, jnp.float32), "x"), 1.0, power=2)
    assert program_store.run(powered.__wrapped__, (("power", 2),), {}, {}) is program_store.NOT_STORED


def test_the_environment_variable_keeps_it_off(tmp_path, monkeypatch):
    monkeypatch.setenv(program_store.STORE_ENV, "off")
    assert program_store.use(tmp_path) is None and program_store.folder() is None
    powered(Scaled(jnp.ones(2, jnp.float32), "x"), 1.0, power=2)
    assert list(tmp_path.iterdir()) == []


def test_a_stored_program_that_fails_to_run_falls_back_to_tracing(store, monkeypatch):
    def broken(self, leaves):
        raise RuntimeError("no such device")

    monkeypatch.setattr(program_store.StoredProgram, "__call__", broken)
    scaled = Scaled(jnp.arange(3.0, dtype=jnp.float32), "x")
    again = powered(scaled, 1.0, power=2)
    np.testing.assert_allclose(np.asarray(again.values), [1.0, 2.0, 5.0])
    assert None in program_store._memo.values()  # not tried again in this process
