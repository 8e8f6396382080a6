"""The whole simulated reproduction (viresad/lab/reproduction.py): its grid and tables."""

from viresad.lab.reproduction import Cell, markdown_tables, reproduce


def test_the_grid_and_its_tables():
    cells = reproduce(seeds=(1,))
    assert Cell("siso", "wl2", "code", "hinf") in cells
    assert Cell("mimo", "wl1", "printed", "mcckf") in cells
    assert Cell("mimo", "wl1", "code", "mcckf") not in cells  # no MIMO code form
    text = markdown_tables(cells)
    assert "**MIMO, WL2**" in text and "*paper: hinf* | testbed | 36561" in text
    # CR(WL2) > CR(WL1), as in the paper, for every controller and equation form
    for cell, runs in cells.items():
        if cell.workload == "wl1":
            heavier = cells[Cell(cell.mode, "wl2", cell.equations, cell.controller)]
            assert heavier[0].completed_requests > runs[0].completed_requests
