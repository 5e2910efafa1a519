"""Table 2 of the paper from the actual conditions and their BF sets (grids built here, the
allocated SprDmp/Dyn sets read from sim/bfsets/), and the state layout of eq. 8."""
from __future__ import annotations

import numpy as np
import pytest

from onboard.bftrans import nearest_bf_distance
from sim import conditions
from sim.cli import main

PAPER_TABLE2 = {  # BFs, DCOB, WF-DCOB, Grid3, WF3, Grid5, WF5
    "3dof-grid": (125, 375, 375, 27, 27, 125, 125),
    "4dof-grid": (256, 768, 768, 81, 81, 625, 625),
    "5dof-dyn": (202, 606, 606, 243, 243, 3125, 3125),
    "5dof-grid": (243, 729, 729, 243, 243, None, None),
    "5dof-sprdmp": (300, 900, 900, 243, 243, None, None),
    "6dof-sprdmp": (300, 900, 900, 729, 729, None, None),
    "7dof-sprdmp": (600, 1800, 1800, 2187, 2187, None, None),
}
EM_COUNT = {"5dof-dyn"}  # the paper's BF count is what EM gave it (200 → 202); ours is what our EM run gave


def em_unit_count(cond: conditions.Condition) -> int:
    """The units the EM run ended with by its own record: started with, plus divisions, less deletions."""
    p = cond.bfset().provenance
    assert p["initial_units"] == 200  # footnote 5
    return p["initial_units"] + p["divisions"] - p["deletions"]


def table2_formulas(cond: conditions.Condition, n_bfs: int) -> tuple[int | None, ...]:
    """|A| = |I|·|K| for DCOB, one wire per DCOB action, N^N_D for GridN and its wires (Sect. 5, eq. 24–27)."""
    per_method = {"dcob": 3 * n_bfs, "wf-dcob": 3 * n_bfs, "grid3": 3**cond.n_dof, "wf3": 3**cond.n_dof,
                  "grid5": 5**cond.n_dof, "wf5": 5**cond.n_dof}
    return (n_bfs, *(per_method[m] if m in cond.methods else None for m in conditions.TABLE2_COLUMNS))


@pytest.mark.parametrize("name", sorted(PAPER_TABLE2))
def test_table2_rows_follow_the_formulas_and_equal_the_paper(name):
    cond = conditions.condition(name)
    row = conditions.table2(names=[name])[name]
    got = (row["bfs"], *(row[m] for m in conditions.TABLE2_COLUMNS))
    if name in EM_COUNT:
        assert got == table2_formulas(cond, em_unit_count(cond)) and got[3:] == PAPER_TABLE2[name][3:]
    else:
        assert got == table2_formulas(cond, PAPER_TABLE2[name][0]) == PAPER_TABLE2[name]


def test_the_dyn_set_is_em_from_200_units_over_the_whole_state():
    """Sect. 7.1.2 and footnote 5: EM started with 200 BFs over the reduced state space (eq. 7, 8)."""
    bfset = conditions.condition("5dof-dyn").bfset()
    p = bfset.provenance
    assert p["method"] == "em" and p["initial_units"] == 200 and p["final_units"] == bfset.n_units
    assert bfset.names == conditions.state_names(5) and bfset.cov_kind == "full"
    assert p["data"]["robot"] == "humanoid" and p["data"]["condition"] == "5dof-dyn"


def test_a_condition_without_its_bf_file_is_reported_missing_not_invented(monkeypatch, tmp_path):
    monkeypatch.setattr(conditions, "BFSETS_DIR", tmp_path)
    table = conditions.table2()
    assert [name for name, row in table.items() if row is None] == ["5dof-dyn", "5dof-sprdmp", "6dof-sprdmp",
                                                                     "7dof-sprdmp"]


def test_committed_spring_damper_sets_are_for_their_conditions():
    for name, sigma in (("5dof-sprdmp", 0.5165),):  # SkyAI's file spans the same joint box
        bfset = conditions.condition(name).bfset()
        assert bfset.provenance["method"] == "spring-damper"
        assert np.sqrt(bfset.cov[0]) == pytest.approx(sigma, rel=0.03)


def test_state_layout_of_eq8():
    assert len(conditions.state_names(5)) == conditions.condition("5dof-grid").state_dim == 21
    assert conditions.condition("7dof-sprdmp").state_dim == 25
    names = conditions.state_names(5)
    assert [names[i] for i in conditions.joint_state_indices(5)] == ["q1", "q2", "q3", "q4", "q5"]


def test_grid_std_matches_skyai_files():
    """SPEC §3: the automatic rule gives SkyAI's std for the 3- and 4-DoF grids."""
    bf3 = conditions.condition("3dof-grid").grid_bfset()
    assert np.sqrt(bf3.cov[0]) == pytest.approx((0.4416, 0.2944, 0.2466), abs=1e-4)
    bf4 = conditions.condition("4dof-grid").grid_bfset()
    assert np.sqrt(bf4.cov[0]) == pytest.approx((0.5888, 0.5888, 0.785, 0.785), abs=1e-3)


def test_couplings_cover_the_paper_joints():
    assert conditions.DOF_COUPLINGS[6][-1] == ((7, 1), (12, -1))
    assert conditions.DOF_COUPLINGS[7][-1] == ((2, 1), (5, -1))
    assert all(len(conditions.DOF_COUPLINGS[n]) == n for n in range(3, 8))


def test_dcob_targets_are_the_bf_centres_with_grid_spacing_as_d_n():
    cond = conditions.condition("3dof-grid")
    bfset = cond.grid_bfset()
    d_n = nearest_bf_distance(bfset.centers, bfset.full_covariances)
    spacing = (np.array(cond.grid.high) - np.array(cond.grid.low)) / 4
    assert np.allclose(d_n, spacing.min())  # nearest neighbour along the finest axis (max norm)


def test_cli_table2_json(capsys):
    assert main(["table2", "--json"]) == 0
    import json

    table = json.loads(capsys.readouterr().out)
    assert table["5dof-grid"]["dcob"] == 729 and table["5dof-grid"]["grid5"] is None
    dyn = conditions.condition("5dof-dyn")
    expected = dict(zip(("bfs", *conditions.TABLE2_COLUMNS), table2_formulas(dyn, em_unit_count(dyn))))
    assert table["5dof-dyn"] == expected and expected["dcob"] == 3 * expected["bfs"]
