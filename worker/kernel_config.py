"""What the render + chamfer kernel of a device is, and how it is compiled: ``KernelConfig``.

One kernel a device, chosen by measurement (docs/benchmarks.md):

- CUDA: ``sweep-raster-patch`` for images up to 256 px a side (15.1 M
  comparisons/s at 128 px on an H100 against 12.2 for ``sweep-raster-sil``),
  ``sweep-raster-sil`` above (3.31 M at 384 px against the patches' 3.07);
  blocks of one warp, coarse tiles of 8 x 8 fine tiles (32 x 32 px: the
  fastest of 4, 8 and 16 at 128 and 384 px), at most 64 registers a thread
  and fast math (both measured faster: ``chamfer_cuda``).
- CPU: ``sweep-raster-mask``, one thread a (candidate, camera), coarse tiles
  of 1 fine tile (4 px) up to 256 px a side and of 2 (8 px) above, where its
  serial lane was fastest; 1 again where a band of the image's width holds
  fewer rows than an 8 px tile (images wider than 2048 px), up to
  ``MAX_CPU_WIDTH``.

``KernelConfig.default(device, image_size)`` gives these; any field can be
changed (``dataclasses.replace``, ``KernelConfig.from_dict`` for the
``--kernel NAME=VALUE`` flags, also as ``kernel = [...]`` in a ``--config``
file's command table), checked when the config is made.
Nothing here reads the environment, and nothing imports Warp: a command line
can build a config before the worker starts.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

# the kernels (``pose_chamfer.LAYOUTS`` maps each to its walk)
PATCH_LAYOUT = "sweep-raster-patch"
SIL_LAYOUT = "sweep-raster-sil"
MASK_LAYOUT = "sweep-raster-mask"
LAYOUTS = (PATCH_LAYOUT, SIL_LAYOUT, MASK_LAYOUT)
# the layouts whose lanes walk together in a block (CUDA, or the CPU with
# ``wp.config.enable_cpu_blocks``), and the one of a thread a (candidate, camera)
BLOCK_LAYOUTS = (PATCH_LAYOUT, SIL_LAYOUT)
# a block layout's lanes count the rows of one piece each (``raster.ITEMS``:
# 15 capsules, 8 polygon edges, 2 polygon interiors)
MIN_BLOCK_LANES = 25
# the largest side that the CUDA defaults call small (the patches' layout)
SMALL_IMAGE = 256
# the CPU kernel's widest image: its band (``pose_chamfer.MASK_BAND_WORDS``, 512
# words) holds 4 rows, one 4 px tile, of an image this wide
MAX_CPU_WIDTH = 4096


def is_cuda(device: Any) -> bool:
    """Whether ``device`` (a name such as "cpu", "cuda", "cuda:1", or a Warp device) is a CUDA device."""
    cuda = getattr(device, "is_cuda", None)
    if cuda is not None:
        return bool(cuda)
    return str(device).startswith("cuda")


def small_image(image_size: tuple[int, int] | None) -> bool:
    """Up to SMALL_IMAGE px a side (or no size given)."""
    return image_size is None or max(image_size) <= SMALL_IMAGE


def cpu_coarse(image_size: tuple[int, int] | None) -> int:
    """The CPU kernel's coarse tiles: 1 fine tile up to 256 px a side, 2 above,
    1 where a band of the image's width holds fewer rows than 8 (wider than 2048 px)."""
    if small_image(image_size):
        return 1
    return 2 if image_size[0] <= 2048 else 1


@dataclass(frozen=True)
class KernelConfig:
    """The render + chamfer kernel and its compile options.

    ``layout``: one of LAYOUTS.  ``block_dim``: lanes a (candidate, camera), 1
    for ``sweep-raster-mask``, at least MIN_BLOCK_LANES for the block layouts.
    ``coarse``: fine (4 px) tiles per coarse tile side, a power of two.
    ``max_registers``: at most so many registers a thread on CUDA (None: the
    compiler's choice).  ``fast_math``: approximate division and square root
    on CUDA.  ``lineinfo``: line information in the CUDA code, so that a
    profiler attributes each instruction to its Python line.
    """

    layout: str
    block_dim: int
    coarse: int
    max_registers: int | None = None
    fast_math: bool = False
    lineinfo: bool = False

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout: expected one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        for name in ("block_dim", "coarse"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if self.coarse & (self.coarse - 1):
            raise ValueError(f"coarse: expected a power of two, got {self.coarse}")
        if self.layout in BLOCK_LAYOUTS and self.block_dim < MIN_BLOCK_LANES:
            raise ValueError(f"block_dim: the {self.layout} layout takes blocks of at least {MIN_BLOCK_LANES} "
                             f"lanes (one a piece of the hand), got {self.block_dim}")
        if self.layout == MASK_LAYOUT and self.block_dim != 1:
            raise ValueError(f"block_dim: the {self.layout} layout runs one thread a (candidate, camera): "
                             f"expected 1, got {self.block_dim}")
        if self.max_registers is not None and (isinstance(self.max_registers, bool)
                                               or not isinstance(self.max_registers, int)
                                               or self.max_registers < 1):
            raise ValueError(f"max_registers: expected a positive integer or None, got {self.max_registers!r}")
        for name in ("fast_math", "lineinfo"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")

    @classmethod
    def default(cls, device: Any = "cpu", image_size: tuple[int, int] | None = None) -> "KernelConfig":
        """The measured kernel of ``device`` for a rig's image size (width, height)."""
        if is_cuda(device):
            layout = PATCH_LAYOUT if small_image(image_size) else SIL_LAYOUT
            return cls(layout, block_dim=32, coarse=8, max_registers=64, fast_math=True)
        return cls(MASK_LAYOUT, block_dim=1, coarse=cpu_coarse(image_size))

    @classmethod
    def from_dict(cls, values: dict, device: Any = "cpu",
                  image_size: tuple[int, int] | None = None) -> "KernelConfig":
        """``default(device, image_size)`` with the fields ``values`` names
        (the ``--kernel`` flags).  A new layout starts from
        that layout's own defaults (the CUDA ones for a block layout, the
        CPU's for the mask), so ``{"layout": "sweep-raster-sil"}`` alone is a
        whole config; unknown names are refused, and each field is checked."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"kernel config: unknown field(s) {', '.join(unknown)}; expected {', '.join(names)}")
        base = cls.default(device, image_size)
        layout = values.get("layout", base.layout)
        if layout != base.layout and layout in LAYOUTS:
            base = cls.default("cuda" if layout in BLOCK_LAYOUTS else "cpu", image_size)
            base = dataclasses.replace(base, layout=layout)
        fields = {**base.to_dict(), **values}
        if fields["max_registers"] in (0, "none", "None"):
            fields["max_registers"] = None
        return cls(**fields)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def compiled_on(self, device: Any) -> "KernelConfig":
        """The config that ``device`` compiles: on the CPU, ``max_registers``,
        ``fast_math`` and ``lineinfo`` reset, since Warp's CPU build takes none
        of them, so that configs which differ only there share one compiled
        module (each CPU compile costs tens of seconds)."""
        if is_cuda(device):
            return self
        return dataclasses.replace(self, max_registers=None, fast_math=False, lineinfo=False)

    def module_options(self) -> dict:
        """The Warp module options the kernel compiles with (``chamfer.chamfer_kernel``):
        forward only, loops of at most 4 iterations unrolled (a loop over the
        primitives compiled once, not 17 times), and this config's CUDA options."""
        return {"enable_backward": False, "max_unroll": 4, "fast_math": self.fast_math, "lineinfo": self.lineinfo}
