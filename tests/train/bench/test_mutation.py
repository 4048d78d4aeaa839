"""`cf-bench mutation`: the mutants it makes, the list of equivalent ones, and a real run."""

from __future__ import annotations

import ast
import json

from train.bench import mutation as bm


def test_mutants_are_listed_in_a_fixed_order_and_each_compiles_to_other_code():
    for name in bm.MODULES:
        first, again = bm.mutants(name), bm.mutants(name)
        assert first == again and first, name
        assert len({m.key for m in first}) == len(first), name  # each key names one mutant
    clean = bm.mutated_code("kinematics", None)
    for m in bm.mutants("kinematics"):
        assert bm.mutated_code("kinematics", m.index).co_code != clean.co_code or \
            bm.mutated_code("kinematics", m.index).co_consts != clean.co_consts, m.key


def test_the_mutator_leaves_docstrings_annotations_messages_and_constants_alone():
    text = bm.source_path("runtime.kinematics").read_text()
    tree = ast.parse(text)
    sites = bm.mutants("kinematics")
    lines = text.splitlines()
    for m in sites:
        assert not lines[m.line - 1].lstrip().startswith(('"""', "def ", "class ")), m.key
    # module-level constants are not mutated: DT_S and friends have their own pins
    module_level = {n.lineno for n in tree.body if isinstance(n, (ast.Assign, ast.AnnAssign))}
    assert not module_level & {m.line for m in sites}


def test_every_listed_equivalent_mutant_still_exists():
    keys = {m.key for name in bm.MODULES for m in bm.mutants(name)}
    assert set(bm.EQUIVALENT) <= keys, set(bm.EQUIVALENT) - keys
    assert all(reason.strip() for reason in bm.EQUIVALENT.values())


def test_the_collision_override_reaction_term_is_a_mutant():
    """The mutation the suite once missed is among those the benchmark makes."""
    keys = [m.key for m in bm.mutants("supervisor")]
    assert any("need = v_f * tau + v_f * v_f / two_b + s_min" in k and "`a + b` -> `a`" in k for k in keys)


def test_cf_bench_mutation_kills_and_reports_on_a_small_module(tmp_path, capsys):
    from train.bench.cli import main

    out = tmp_path / "mutation.json"
    assert main(["mutation", "--module", "kinematics", "--max-mutants", "3", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    k = r["modules"]["kinematics"]
    assert k["mutants"] == 3 and k["killed"] + k["survived"] == 3 and 0 <= k["score"] <= 1
    assert r["unexplained_survivors"] == len(r["survivors"]) == k["survived"] - len(r["explained"])
    text = capsys.readouterr().out
    assert "kinematics" in text and f"unexplained survivors: {r['unexplained_survivors']}" in text
    assert main(["mutation", "--max-mutants", "0"]) == 2
