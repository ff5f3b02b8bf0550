"""bench.machine: CPU model and widest vector extension from /proc/cpuinfo text."""

import os

from physcap_jax.bench.machine import cpu_flags, cpu_model, isa_cap, machine_fields, widest_isa

X86 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7B13
flags\t\t: fpu sse4_2 avx avx2 fma
"""
X86_512 = "model name\t: Intel(R) Xeon(R) Processor\nflags\t: sse4_2 avx avx2 avx512f avx512bw\n"
ARM = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes\nCPU implementer\t: 0x41\n"


def test_parse():
    assert cpu_model(X86) == "AMD EPYC 7B13"
    assert widest_isa(cpu_flags(X86)) == "avx2"
    assert widest_isa(cpu_flags(X86_512)) == "avx512f"
    assert widest_isa(cpu_flags(ARM)) == "asimd"
    assert widest_isa(set()) == "unknown"


def test_this_machine():
    f = machine_fields()
    extra = {"isa_cap"} if isa_cap() else set()
    if os.environ.get("PHYSCAP_NATIVE_LIB"):
        extra.add("native_lib")
    assert set(f) == {"cpu", "isa"} | extra
    assert f["cpu"] and f["isa"]


def test_isa_cap():
    assert isa_cap("") is None
    assert isa_cap("--xla_force_host_platform_device_count=2") is None
    assert isa_cap("--xla_force_host_platform_device_count=2 --xla_cpu_max_isa=AVX2") == "avx2"
