"""What a benchmark's figures were measured on: the CPU's identity, for every report's JSON."""

from __future__ import annotations

from pathlib import Path

# the instruction sets OpenVINO's kernels choose among: what separates two "AMD EPYC" VMs
KERNEL_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def cpu_identity() -> dict:
    """Vendor, family, model and the kernel-relevant flags of the CPU (/proc/cpuinfo; {} where
    there is none): a model name such as "AMD EPYC" alone does not tell Zen 1 from Zen 4."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields = dict(line.split(":", 1) for line in text.split("\n\n")[0].splitlines() if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = set(fields.get("flags", "").split())
    return {
        "vendor": fields.get("vendor_id"),
        "family": fields.get("cpu family"),
        "model": fields.get("model"),
        "model_name": fields.get("model name"),
        "flags": [f for f in KERNEL_FLAGS if f in flags],
    }
