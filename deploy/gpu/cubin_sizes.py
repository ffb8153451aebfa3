"""Static size of each CUDA kernel, compiled here for sm_90.

Warp's NVRTC compiles without a GPU, so two versions of a kernel can be
compared on any machine before device time is spent: the number of SASS
instructions of each kernel (its ``.text`` section / 16 bytes) and, with
``--hash``, a digest of that section.  A size says nothing about speed; it
says whether a change that should not touch a kernel's code (a function
split, a rename) did.

    python deploy/gpu/cubin_sizes.py sweep-raster-patch sweep-raster-sil    # the chamfer kernels, CUDA defaults
    python deploy/gpu/cubin_sizes.py sweep-raster-patch --set max_registers=80 --set fast_math=false
    python deploy/gpu/cubin_sizes.py sweep-raster-patch sweep-raster-sil --forearm    # ChamferSettings.forearm's
    python deploy/gpu/cubin_sizes.py worker.kinematics worker.distance_transform   # a module's kernels
    PYTHONPATH=ab/measured:. python deploy/gpu/cubin_sizes.py sweep-raster-sil      # another copy first
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import struct
import sys
import tempfile

# after PYTHONPATH, so that another copy of a package can come first
sys.path.append(os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))


def text_sections(cubin: bytes) -> dict[str, bytes]:
    """{kernel symbol: its .text section} of an ELF64 CUDA binary."""
    if cubin[:4] != b"\x7fELF" or cubin[4] != 2:
        raise ValueError("not an ELF64 image")
    (shoff,) = struct.unpack_from("<Q", cubin, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", cubin, 0x3A)

    def header(i: int) -> tuple:
        return struct.unpack_from("<IIQQQQIIQQ", cubin, shoff + i * shentsize)

    names_at = header(shstrndx)[4]
    sections = {}
    for i in range(shnum):
        h = header(i)
        name = cubin[names_at + h[0]: cubin.index(b"\0", names_at + h[0])].decode()
        if name.startswith(".text."):
            sections[name[len(".text."):]] = cubin[h[4]: h[4] + h[5]]
    return sections


def text_sizes(cubin: bytes) -> dict[str, int]:
    """{kernel symbol: bytes of its .text section} of an ELF64 CUDA binary."""
    return {name: len(body) for name, body in text_sections(cubin).items()}


def parse_settings(settings: list[str]) -> dict:
    """``--set NAME=VALUE`` pairs as ``KernelConfig.from_dict`` values (ints, booleans, none)."""
    values = {}
    for item in settings:
        name, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        lowered = text.strip().lower()
        if lowered in ("true", "false"):
            values[name] = lowered == "true"
        elif lowered == "none":
            values[name] = None
        else:
            try:
                values[name] = int(text)
            except ValueError:
                values[name] = text
    return values


def target_module(target: str, settings: dict | None = None, forearm: bool = False):
    """The Warp module of ``target``: a layout's chamfer kernel for a CUDA
    device (``KernelConfig.from_dict`` with ``settings``; ``forearm``: its
    variant with the candidates' forearms), or a Python module's."""
    from worker.kernel_config import LAYOUTS, KernelConfig

    if target in LAYOUTS:
        from worker.pose_chamfer import layout_kernel

        config = KernelConfig.from_dict({"layout": target, **(settings or {})}, device="cuda")
        return layout_kernel(config, forearm).module, config.block_dim
    return importlib.import_module(target), None


def compile_sections(target: str, block_dim: int | None = None, arch: int = 90,
                     settings: dict | None = None, forearm: bool = False) -> tuple[str, dict[str, bytes]]:
    """(what was compiled, {kernel: its SASS}) of ``target`` (``target_module``) for
    sm_``arch`` with blocks of ``block_dim`` lanes (None: the config's, else 32;
    this process's module options change: run it alone)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    module, config_lanes = target_module(target, settings, forearm)
    lanes = block_dim or config_lanes or 32
    wp.set_module_options({"block_dim": lanes}, module=module)
    with tempfile.TemporaryDirectory() as folder:
        paths = wp.compile_aot_module(module, arch=arch, use_ptx=False, module_dir=folder)
        with open(paths[0], "rb") as f:
            sections = text_sections(f.read())
    return f"{target} ({getattr(module, '__file__', None) or module.name})", sections


def compile_sizes(target: str, block_dim: int | None = None, arch: int = 90,
                  settings: dict | None = None, forearm: bool = False) -> tuple[str, dict[str, int]]:
    """(what was compiled, {kernel: SASS instructions}); see ``compile_sections``."""
    what, sections = compile_sections(target, block_dim, arch, settings, forearm)
    return what, {name: len(body) // 16 for name, body in sections.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("targets", nargs="+", help="a layout (sweep-raster-patch, ...) or a module (worker.kinematics)")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                    help="a KernelConfig field of the layouts' configs, e.g. max_registers=80")
    ap.add_argument("--block-dim", type=int, default=None, help="lanes a block (default: the config's, else 32)")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--forearm", action="store_true",
                    help="the layouts' kernels with the candidates' forearms (ChamferSettings.forearm)")
    ap.add_argument("--hash", action="store_true", help="also a digest of each kernel's SASS")
    ap.add_argument("--json", action="store_true", help="print {kernel: instructions} as JSON")
    args = ap.parse_args(argv)
    settings = parse_settings(args.settings)
    results = {}
    for target in args.targets:
        what, sections = compile_sections(target, args.block_dim, args.arch, settings, args.forearm)
        sizes = {name: len(body) // 16 for name, body in sections.items()}
        results.update(sizes)
        if args.json:
            continue
        print(f"{what} (sm_{args.arch}): SASS instructions")
        for name, size in sorted(sizes.items()):
            digest = f"  {hashlib.sha256(sections[name]).hexdigest()[:16]}" if args.hash else ""
            print(f"  {name.split('_cuda_kernel')[0]:48s} {size:7,d}{digest}")
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
