"""``KernelConfig``: the measured defaults of each device, and the checks that name the field."""
from __future__ import annotations

import dataclasses

import pytest

from worker.kernel_config import LAYOUTS, MIN_BLOCK_LANES, KernelConfig


def test_device_defaults_are_the_measured_kernels() -> None:
    cpu = [KernelConfig.default("cpu", (s, s)) for s in (128, 256, 384)]
    assert {c.layout for c in cpu} == {"sweep-raster-mask"} and {c.block_dim for c in cpu} == {1}
    assert [c.coarse for c in cpu] == [1, 1, 2]
    assert (cpu[0].max_registers, cpu[0].fast_math, cpu[0].lineinfo) == (None, False, False)
    # a band of the image's width holds fewer rows than an 8 px tile: 4 px tiles
    assert [KernelConfig.default("cpu", (w, 64)).coarse for w in (2048, 2049, 4096)] == [2, 1, 1]
    cuda = {s: KernelConfig.default("cuda:0", (s, s)) for s in (128, 256, 384, 1024)}
    assert {s: c.layout for s, c in cuda.items()} == {128: "sweep-raster-patch", 256: "sweep-raster-patch",
                                                      384: "sweep-raster-sil", 1024: "sweep-raster-sil"}
    assert KernelConfig.default("cuda", (257, 64)).layout == "sweep-raster-sil"
    assert KernelConfig.default("cuda") == KernelConfig("sweep-raster-patch", 32, 8, 64, True, False)
    assert {(c.block_dim, c.coarse, c.max_registers, c.fast_math) for c in cuda.values()} == {(32, 8, 64, True)}


def test_a_warp_device_counts_by_its_kind() -> None:
    import types

    gpu = types.SimpleNamespace(is_cuda=True)
    assert KernelConfig.default(gpu, (128, 128)).layout == "sweep-raster-patch"


def test_from_dict_overrides_the_defaults_and_a_new_layout_starts_from_its_own() -> None:
    assert KernelConfig.from_dict({}, "cuda", (384, 384)) == KernelConfig.default("cuda", (384, 384))
    got = KernelConfig.from_dict({"max_registers": 80, "fast_math": False}, "cuda", (128, 128))
    assert (got.layout, got.max_registers, got.fast_math) == ("sweep-raster-patch", 80, False)
    # the CUDA kernel asked for on the CPU (to run with cpu blocks): its own block and tiles
    patch = KernelConfig.from_dict({"layout": "sweep-raster-patch"}, "cpu", (128, 128))
    assert (patch.block_dim, patch.coarse, patch.max_registers) == (32, 8, 64)
    mask = KernelConfig.from_dict({"layout": "sweep-raster-mask"}, "cuda", (384, 384))
    assert (mask.block_dim, mask.coarse, mask.fast_math) == (1, 2, False)
    assert KernelConfig.from_dict({"max_registers": 0}, "cuda").max_registers is None
    assert KernelConfig.from_dict(got.to_dict()) == got
    assert dataclasses.replace(got, coarse=4).coarse == 4


@pytest.mark.parametrize(("values", "message"), [
    ({"layout": "tiles"}, "layout: expected one of sweep-raster-patch, sweep-raster-sil, sweep-raster-mask, "
                          "got 'tiles'"),
    ({"colour": 1}, "kernel config: unknown field"),
    ({"coarse": 3}, "coarse: expected a power of two, got 3"),
    ({"coarse": 0}, "coarse: expected a positive integer, got 0"),
    ({"block_dim": "32"}, "block_dim: expected a positive integer, got '32'"),
    ({"block_dim": 16}, f"block_dim: the sweep-raster-patch layout takes blocks of at least {MIN_BLOCK_LANES}"),
    ({"layout": "sweep-raster-mask", "block_dim": 32}, "block_dim: the sweep-raster-mask layout runs one thread"),
    ({"max_registers": -4}, "max_registers: expected a positive integer or None, got -4"),
    ({"fast_math": "yes"}, "fast_math: expected true or false, got 'yes'"),
])
def test_bad_fields_are_refused_by_name(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        KernelConfig.from_dict(values, "cuda", (128, 128))


def test_the_block_layouts_minimum_is_a_lane_a_piece_of_the_hand() -> None:
    from worker.raster import ITEMS

    assert MIN_BLOCK_LANES == int(ITEMS)
    assert set(LAYOUTS) == set(__import__("worker.pose_chamfer", fromlist=["LAYOUTS"]).LAYOUTS)


def test_module_options_come_from_the_config() -> None:
    config = KernelConfig.from_dict({"lineinfo": True}, "cuda")
    assert config.module_options() == {"enable_backward": False, "max_unroll": 4, "fast_math": True,
                                       "lineinfo": True}



def test_the_cpu_compiles_one_kernel_for_configs_that_differ_only_in_cuda_options() -> None:
    from worker.pose_chamfer import layout_kernel

    cuda = KernelConfig.from_dict({"lineinfo": True}, "cuda")
    other = dataclasses.replace(cuda, fast_math=False, max_registers=None, lineinfo=False)
    assert cuda.compiled_on("cuda") is cuda
    assert cuda.compiled_on("cpu") == other.compiled_on("cpu") == other
    # one Warp kernel (one module, one compile) on the CPU; two on CUDA, where the options change the code
    assert layout_kernel(cuda, device="cpu") is layout_kernel(other, device="cpu")
    assert layout_kernel(cuda, device="cuda") is not layout_kernel(other, device="cuda")
    # a change that alters the CPU's code still makes a kernel of its own
    wider = dataclasses.replace(other, layout="sweep-raster-sil")
    assert layout_kernel(wider, device="cpu") is not layout_kernel(other, device="cpu")


# --- --kernel NAME=VALUE: what the commands hand to KernelConfig.from_dict ----------

def test_kernel_flags_parse_by_type_and_read_back() -> None:
    from coordinator.cli.options import kernel_arguments, kernel_overrides

    got = kernel_overrides(["coarse=2", "fast_math=TRUE", "max_registers=none", "lineinfo=false",
                            "layout=sweep-raster-sil", "block-dim=64"], "cuda")
    assert got == {"coarse": 2, "fast_math": True, "max_registers": None, "lineinfo": False,
                   "layout": "sweep-raster-sil", "block_dim": 64}
    args = kernel_arguments(got)
    assert args[::2] == ["--kernel"] * len(got) and "max_registers=none" in args and "fast_math=true" in args
    assert kernel_overrides(args[1::2], "cuda") == got
    # a later flag overrides an earlier one, and nothing given changes nothing
    assert kernel_overrides(["coarse=2", "coarse=4"]) == {"coarse": 4} and kernel_overrides([]) == {}


@pytest.mark.parametrize(("pairs", "message"), [
    (["colour=1"], "--kernel colour: unknown field; expected one of layout, block_dim, coarse, max_registers, "
                   "fast_math, lineinfo"),
    (["coarse"], "--kernel coarse: expected NAME=VALUE"),
    (["coarse=3"], "--kernel coarse: expected a power of two, got 3"),
    (["coarse=two"], "--kernel coarse: expected a positive integer, got 'two'"),
    # the CPU's kernel runs one thread a (candidate, camera)
    (["block_dim=32"], "--kernel block_dim: the sweep-raster-mask layout runs one thread"),
    (["fast_math=yes"], "--kernel fast_math: expected true or false, got 'yes'"),
])
def test_bad_kernel_flags_name_the_field(pairs: list, message: str) -> None:
    from coordinator.cli.options import kernel_overrides

    with pytest.raises(ValueError, match="^" + message.replace("(", r"\(")):
        kernel_overrides(pairs, "cpu")


def test_the_help_names_every_field() -> None:
    from coordinator.cli.options import KERNEL_HELP

    assert all(f.name in KERNEL_HELP for f in dataclasses.fields(KernelConfig))


def test_the_evaluator_builds_its_kernels_with_the_overrides() -> None:
    from common.hand import HandShape
    from common.rig import default_rig
    from worker.evaluators import LocalEvaluator

    cams = default_rig(2, (48, 48))
    ev = LocalEvaluator(HandShape.default(), cams, threads=2, kernel={"coarse": 2})
    assert [k.config for k in ev.kernels] == [ev.kernel_config] * 2
    assert ev.kernel_config == KernelConfig("sweep-raster-mask", 1, 2)
    # none given: the device's default for the rig's image size, as WarpPoseChamfer chooses alone
    assert LocalEvaluator(HandShape.default(), cams, threads=1).kernel_config == KernelConfig.default("cpu", (48, 48))
    with pytest.raises(ValueError, match="kernel: the numpy backend runs no Warp kernel"):
        LocalEvaluator(HandShape.default(), cams, backend="numpy", kernel={"coarse": 2})
    assert LocalEvaluator(HandShape.default(), cams, backend="numpy").kernel_config is None


def test_track_settings_check_the_overrides() -> None:
    from coordinator.track import TrackSettings

    assert TrackSettings(model="constrained", kernel={"coarse": 2}).to_dict()["kernel"] == {"coarse": 2}
    with pytest.raises(ValueError, match="^kernel coarse: expected a power of two"):
        TrackSettings(model="constrained", kernel={"coarse": 3})
    with pytest.raises(ValueError, match="numpy backend"):
        TrackSettings(model="constrained", backend="numpy", kernel={"coarse": 2})


def test_the_kernel_bench_times_the_overridden_kernel() -> None:
    from coordinator.bench.kernels import measure
    from coordinator.bench.scene import bench_scene

    scene = bench_scene(32, 4, num_cameras=2)
    for backend in ("warp-cpu", "warp-cpu-threads"):
        m = measure(backend, scene, repeats=1, sub_batch=1, command="", threads=2, kernel={"coarse": 2})
        assert (m.details["layout"], m.details["coarse"]) == ("sweep-raster-mask", 2)
