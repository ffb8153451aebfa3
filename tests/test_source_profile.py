"""deploy/gpu/source_profile.py: the instruction classes of an ncu source page."""
from __future__ import annotations

from pathlib import Path

import pytest
from gpu_tools import load


PAGE = '''"Kernel Name","sweep_chamfer_kernel_cuda_kernel_forward",
"Address","Source","Warp Stall Sampling (All Samples)","Instructions Executed","Thread Instructions Executed"
"0x10","      IMAD.WIDE R2, R3, 0x4, R4","5","300","9600"
"0x20","  @P0 LDG.E R5, [R2.64]","9","100","1600"
"0x30","      FFMA R6, R5, R5, R6","2","100","3200"
"0x40","      LDS R7, [R8+0x20]","1","0","0"
'''


def test_classes_and_lanes_of_a_source_page(tmp_path: Path, capsys) -> None:
    module = load("source_profile")
    path = tmp_path / "page.csv"
    path.write_text(PAGE)
    warp, lanes, by_class = module.summarise(str(path))
    assert (warp, lanes) == (500.0, 14400.0)
    assert by_class == {"integer and address": 300.0, "global memory": 100.0, "float arithmetic": 100.0,
                        "shared memory": 0.0}
    assert module.main([str(path), "--comparisons", "4"]) == 0
    out = capsys.readouterr().out
    assert "mean active lanes 28.8 of 32" in out and "a comparison 125" in out and "integer and address         60.0%" in out


def test_a_page_without_counters_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "source.csv"
    path.write_text('"File Name","x.py"\n"Line No","Source"\n"1","pass"\n')
    with pytest.raises(SystemExit, match="no 'Instructions Executed' column"):
        load("source_profile").summarise(str(path))
