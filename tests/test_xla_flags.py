"""vicjax's XLA flag merge: user flags win, unknown-to-XLA flags are never added."""

import os
import subprocess
import sys

from vicjax import _xla


def test_merge_keeps_user_flags_and_adds_missing():
    assert _xla.merged_xla_flags(None) == "--xla_cpu_use_fusion_emitters=false"
    assert _xla.merged_xla_flags("--a=1") == "--a=1 --xla_cpu_use_fusion_emitters=false"
    assert _xla.merged_xla_flags("--xla_cpu_use_fusion_emitters=true") == "--xla_cpu_use_fusion_emitters=true"


def test_small_cpu_gets_single_threaded_eigen():
    assert _xla.cpu_flags(2)["--xla_cpu_multi_thread_eigen"] == "false"
    assert "--xla_cpu_multi_thread_eigen" not in _xla.cpu_flags(16)
    assert _xla.cpu_flags(16)["--xla_cpu_use_fusion_emitters"] == "false"


def test_flag_gated_by_jaxlib_version():
    assert _xla.flags_supported((0, 10))
    assert _xla.flags_supported((0, 9))
    assert not _xla.flags_supported((0, 11))
    assert not _xla.flags_supported((1, 0))


def _flags_after_import(env):
    code = "import os, vicjax; print(os.environ.get('XLA_FLAGS', ''))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_import_applies_flag_in_a_fresh_process():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "VICJAX_KEEP_XLA_FLAGS")}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    flags = _flags_after_import(env)
    if _xla.flags_supported():
        assert flags == _xla.merged_xla_flags("--xla_force_host_platform_device_count=2", _xla.cpu_flags())
        assert "--xla_cpu_use_fusion_emitters=false" in flags
    else:
        assert flags == "--xla_force_host_platform_device_count=2"
    env["VICJAX_KEEP_XLA_FLAGS"] = "1"
    assert _flags_after_import(env) == "--xla_force_host_platform_device_count=2"
