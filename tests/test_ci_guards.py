"""CI must not pass silently without the OpenGL parity tests: with CI=true a missing GL context fails them."""

import pytest

import test_render


def test_missing_gl_skips_locally_and_fails_in_ci(monkeypatch):
    monkeypatch.setattr(test_render, "_gl_error", lambda: "RuntimeError: no EGL display")
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no headless OpenGL context.*no EGL display"):
        test_render._need_gl()
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI must run the OpenGL parity tests"):
        test_render._need_gl()
    monkeypatch.setattr(test_render, "_gl_error", lambda: None)
    test_render._need_gl()  # a working context: nothing raised
