"""Click parameter types and options that several phalanx commands share."""
from __future__ import annotations

import click


class SpinMs(click.ParamType):
    """``--spin-ms``: milliseconds, or "auto" (None: the process decides, common.netpoll)."""

    name = "MS|auto"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, float):
            return value
        from common.netpoll import parse_spin_ms  # zmq only where the option is used

        try:
            return parse_spin_ms(value)
        except ValueError as e:
            self.fail(str(e), param, ctx)


SPIN_MS = SpinMs()


# --- --kernel NAME=VALUE ----------------------------------------------------------

KERNEL_HELP = (
    "One field of the render + chamfer kernel's config (layout, block_dim, coarse, max_registers, fast_math, "
    "lineinfo), e.g. coarse=2; repeatable.  VALUE: an integer, true/false, none or a name; the other fields "
    "keep the device's default for the image size.  In --config: kernel = [\"coarse=2\"].")


class Repeatable(click.Option):
    """A ``multiple`` option whose --config default may be one string as well as a list
    (``kernel = "coarse=2"`` means ``kernel = ["coarse=2"]``, not its characters)."""

    def type_cast_value(self, ctx, value):
        if self.multiple and isinstance(value, str):
            value = (value,)
        return super().type_cast_value(ctx, value)


def kernel_option(where: str):
    """``--kernel NAME=VALUE`` (repeatable), its help ending with ``where`` it applies."""
    return click.option("--kernel", "kernel", cls=Repeatable, multiple=True, metavar="NAME=VALUE",
                        help=f"{KERNEL_HELP}  {where}")


class CentimetresOrOff(click.ParamType):
    """A length in world units (cm) >= 0, or "off" (None)."""

    name = "CM|off"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, float):
            return value
        if str(value).strip().lower() == "off":
            return None
        try:
            cm = float(value)
        except ValueError:
            self.fail(f"{value!r}: expected a number of world units (cm) >= 0, or off", param, ctx)
        if not (cm >= 0 and cm < float("inf")):
            self.fail(f"{value!r}: expected a number of world units (cm) >= 0, or off", param, ctx)
        return cm


def wrist_cut_option(whose: str, default: float | None = None):
    """``--wrist-cut CM|off``: the forearm left out of the silhouettes
    (common/wrist.py), beyond ``whose`` wrist."""
    return click.option("--wrist-cut", type=CentimetresOrOff(), default=default,
                        help="Leave out of each silhouette the forearm beyond this many world units (cm) proximal "
                             f"of {whose} wrist (a cylinder about the hand's axis, common/wrist.py): the part of a "
                             "camera's silhouette no part of the hand model explains; off: keep every pixel. "
                             f"Default: {'off' if default is None else f'{default:g}'}.")


def forearm_option(where: str = "", default: float | None = None):
    """``--forearm CM|off``: every candidate's own forearm in the camera half
    (ChamferSettings.forearm), its help ending with ``where`` it applies."""
    return click.option("--forearm", type=CentimetresOrOff(), default=default,
                        help="Let every candidate's own forearm, from this many world units (cm) proximal of its "
                             "wrist to beyond the image, explain the silhouette pixels it covers (the camera "
                             "half of the chamfer; common/wrist.py); off: none. CPU and CUDA kernels, and numpy. "
                             f"Default: {'off' if default is None else f'{default:g}'}." + (f"  {where}" if where else ""))


def kernel_value(text: str):
    """A ``--kernel`` VALUE: an integer, true / false, none, else the text itself (a layout's name)."""
    word = text.strip()
    if word.lower() in ("true", "false"):
        return word.lower() == "true"
    if word.lower() == "none":
        return None
    try:
        return int(word)
    except ValueError:
        return word


def kernel_overrides(pairs, device: str = "cpu") -> dict:
    """``--kernel NAME=VALUE`` pairs as the overrides ``KernelConfig.from_dict`` takes,
    checked on ``device``'s defaults, so that a bad field fails before any work
    (a ValueError naming it: one line, ``friendly``).  A field given twice keeps
    its last value, as a later flag overrides an earlier one."""
    import dataclasses

    from worker.kernel_config import KernelConfig

    names = [f.name for f in dataclasses.fields(KernelConfig)]
    out = {}
    for pair in pairs:
        name, sep, text = str(pair).partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise ValueError(f"--kernel {pair}: expected NAME=VALUE, e.g. coarse=2")
        if name not in names:
            raise ValueError(f"--kernel {name}: unknown field; expected one of {', '.join(names)}")
        out[name] = kernel_value(text)
    try:
        KernelConfig.from_dict(out, device)
    except ValueError as e:
        raise ValueError(f"--kernel {e}") from None
    return out


def kernel_arguments(overrides: dict) -> list[str]:
    """The ``--kernel`` flags that ``kernel_overrides`` reads back as ``overrides``
    (a local worker's command line, a benchmark's reproduce line)."""
    def text(value) -> str:
        if value is None:
            return "none"
        return str(value).lower() if isinstance(value, bool) else str(value)

    return [arg for name, value in overrides.items() for arg in ("--kernel", f"{name}={text(value)}")]


def _gpu_list(_ctx, _param, value):
    if value is None:
        return None
    try:
        ids = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected GPU numbers separated by commas, e.g. 0,1") from None
    if not ids or any(i < 0 for i in ids):
        raise click.BadParameter(f"{value!r}: expected GPU numbers >= 0, e.g. 0,1")
    return ids


def gpus_option():
    """``--gpus 0,1``: the GPUs that --workers' local workers take in turn."""
    return click.option("--gpus", callback=_gpu_list, default=None, metavar="0,1,...",
                        help="With --workers and --device cuda: the GPUs the local workers take in turn (worker "
                             "i on the i-th mod their number); default every GPU Warp sees.")
