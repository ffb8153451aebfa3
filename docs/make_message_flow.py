"""Draw docs/message_flow.png, the coordinator <-> worker message sequence (run: python docs/make_message_flow.py)."""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

LANES = {"coordinator": 0.0, "worker A\n(cam_0)": 1.0, "worker B\n(cam_1)": 2.0}
# (from lane, to lane, label, colour); rows run top to bottom
STEPS = [
    (1, 0, "REGISTER (version, name, device)", "tab:gray"),
    (2, 0, "REGISTER", "tab:gray"),
    (0, 1, "CONFIGURE (session, hand, cam_0 calibration, slice 1/1)", "tab:blue"),
    (0, 2, "CONFIGURE (session, hand, cam_1 calibration, slice 1/1)", "tab:blue"),
    (0, 1, "FRAME f: silhouette cam_0 (uint8)  -> worker computes DT", "tab:green"),
    (0, 2, "FRAME f: silhouette cam_1", "tab:green"),
    (0, 1, "EVAL req 7: poses (N, 27) float32", "tab:orange"),
    (0, 2, "EVAL req 8: poses (N, 27) float32", "tab:orange"),
    (1, 0, "RESULT req 7: d (1, N) float32", "tab:red"),
    (2, 0, "RESULT req 8: d (1, N)   -> weights, resample", "tab:red"),
    (0, 1, "PING", "tab:purple"),
    (1, 0, "PONG", "tab:purple"),
    (0, 2, "EVAL req 9 ... no answer before the deadline", "tab:orange"),
    (0, 0, "worker B lost: re-send req 9 to another cam_1 worker,\nor finish the iteration without cam_1 (NaN row)", "black"),
    (0, 1, "BYE (session over)", "tab:gray"),
    (0, 2, "BYE", "tab:gray"),
]


def main(out: Path) -> None:
    fig, ax = plt.subplots(figsize=(8.5, 6.4), dpi=110)
    n = len(STEPS)
    for name, x in LANES.items():
        ax.plot([x, x], [0.3, n + 0.6], color="0.6", lw=1.2, zorder=1)
        ax.text(x, n + 0.9, name, ha="center", va="bottom", fontsize=10, weight="bold")
    for i, (a, b, label, colour) in enumerate(STEPS):
        y = n - i
        xa, xb = list(LANES.values())[a], list(LANES.values())[b]
        if a == b:
            ax.text(xa + 0.05, y, label, fontsize=8, va="center", color=colour, style="italic")
            continue
        ax.annotate("", xy=(xb, y), xytext=(xa, y),
                    arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.3), zorder=2)
        ax.text(min(xa, xb) + 0.06, y + 0.12, label, fontsize=7.5, ha="left", va="bottom", color=colour)
    ax.set_xlim(-0.25, 2.35)
    ax.set_ylim(0, n + 2.2)
    ax.axis("off")
    ax.set_title("phalanx: one frame of distributed tracking (protocol version 1)", fontsize=11)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main(Path(__file__).with_name("message_flow.png"))
