"""The renderer factory's rasterizer setting: on the calling thread unless the user chose."""

import os

from pydrake.geometry import RenderEngineVtkParams

from systems.perception.rasterizer import (
    RASTERIZER_THREADS_VARIABLE,
    MakeCallerThreadRenderEngineVtk,
)


def test_rasterizes_on_the_calling_thread_by_default(monkeypatch):
    monkeypatch.delenv(RASTERIZER_THREADS_VARIABLE, raising=False)
    engine = MakeCallerThreadRenderEngineVtk(RenderEngineVtkParams(backend="EGL"))
    assert engine is not None

    assert os.environ[RASTERIZER_THREADS_VARIABLE] == "0"


def test_keeps_the_users_thread_count(monkeypatch):
    monkeypatch.setenv(RASTERIZER_THREADS_VARIABLE, "3")
    MakeCallerThreadRenderEngineVtk(RenderEngineVtkParams(backend="EGL"))

    assert os.environ[RASTERIZER_THREADS_VARIABLE] == "3"
