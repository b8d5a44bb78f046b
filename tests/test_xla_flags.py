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
        assert flags == _xla.merged_xla_flags("--xla_force_host_platform_device_count=2", _xla.wanted_flags())
        assert "--xla_cpu_use_fusion_emitters=false" in flags
    else:
        assert flags == _xla.merged_xla_flags("--xla_force_host_platform_device_count=2", _xla.wanted_flags())
        assert "--xla_cpu_use_fusion_emitters" not in flags
    env["VICJAX_KEEP_XLA_FLAGS"] = "1"
    assert _flags_after_import(env) == "--xla_force_host_platform_device_count=2"


def test_gpu_determinism_flag_gated_and_optional():
    assert _xla.gpu_flags_supported((0, 10)) and _xla.gpu_flags_supported((0, 11))
    assert not _xla.gpu_flags_supported((0, 9)) and not _xla.gpu_flags_supported((0, 12))
    # jaxlib 0.11 (the GPU machine's): no CPU flags, the GPU one only, unless opted out
    assert _xla.wanted_flags((0, 11), cores=16) == {"--xla_gpu_deterministic_ops": "true"}
    assert _xla.wanted_flags((0, 11), cores=16, gpu_deterministic=False) == {}
    both = _xla.wanted_flags((0, 10), cores=2)
    assert both["--xla_gpu_deterministic_ops"] == "true" and both["--xla_cpu_use_fusion_emitters"] == "false"
    assert _xla.wanted_flags((0, 12), cores=2) == {}  # an unknown release gets nothing XLA could abort on


def test_gpu_determinism_opt_out_in_a_fresh_process():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "VICJAX_KEEP_XLA_FLAGS")}
    env["VICJAX_GPU_DETERMINISTIC"] = "1"
    on = _flags_after_import(env)
    env["VICJAX_GPU_DETERMINISTIC"] = "0"
    off = _flags_after_import(env)
    assert "--xla_gpu_deterministic_ops" not in off
    assert ("--xla_gpu_deterministic_ops=true" in on) == _xla.gpu_flags_supported()
    # the flag is accepted by this jaxlib: a computation runs with it
    code = "import vicjax, jax.numpy as jnp; print(float((jnp.ones(3) + 1).sum()))"
    env["VICJAX_GPU_DETERMINISTIC"] = "1"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "6.0", out.stderr[-2000:]
