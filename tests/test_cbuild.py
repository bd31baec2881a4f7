"""models.cbuild / offboard.ocp.compile_function: the compiled-function cache."""
from __future__ import annotations

import shutil

import casadi as ca
import pytest

from models.cbuild import gcc_shared
from offboard.ocp import compile_function

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


def _f(name: str, op) -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function(name, [x], [op(x) * 2.0])


def test_a_cached_function_is_not_generated_again_and_a_changed_one_is_a_new_library(tmp_path, monkeypatch):
    monkeypatch.setenv("QUADGP_CACHE", str(tmp_path))
    first = compile_function(_f("f", ca.sin))
    assert first.route == "gcc" and first.path.exists() and first.compile_time > 0
    assert float(first.function([0.3, 0.0])[0]) == pytest.approx(2.0 * 0.29552020666133955, abs=1e-15)

    def no_codegen(*a, **k):
        raise AssertionError("C generated for a function already in the cache")

    monkeypatch.setattr(ca, "CodeGenerator", no_codegen)
    again = compile_function(_f("f", ca.sin))          # rebuilt from scratch: the same graph
    assert again.path == first.path and again.compile_time == 0.0
    with pytest.raises(AssertionError, match="C generated"):
        compile_function(_f("f", ca.cos))              # another graph under the same name: a miss
    monkeypatch.undo()
    monkeypatch.setenv("QUADGP_CACHE", str(tmp_path))
    other = compile_function(_f("f", ca.cos))
    assert other.path != first.path and float(other.function([0.0, 0.0])[0]) == 2.0


def test_a_callable_source_needs_the_text_that_keys_it(tmp_path):
    with pytest.raises(TypeError, match="key_source"):
        gcc_shared(lambda: "int f(void){return 1;}", "f", cache=tmp_path)
    so, now = gcc_shared(lambda: "int f(void){return 1;}", "f", cache=tmp_path, key_source="f v1")
    assert now and so.exists()
    assert gcc_shared(lambda: "never compiled", "f", cache=tmp_path, key_source="f v1") == (so, False)
