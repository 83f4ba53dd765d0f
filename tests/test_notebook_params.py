"""The plan -> notebook boundary (ulee_core.notebook_params): parameters read off a notebook's own cell, and the
check that turns papermill's silent acceptance of a misspelled name or a wrong kind of value into an error."""

import dataclasses
from pathlib import Path

import pytest

from ulee_core import notebook_params, pipeline, plans
from ulee_core.plans import Task

SOURCE = """# %% [markdown]
# # A notebook

# %% tags=["parameters"]
run_dir = "random"  # a run directory
steps = []
rate = 0.5  # a float
progress = True

# %%
print(run_dir)
"""


def test_the_parameters_are_the_literal_assignments_of_the_parameters_cell():
    got = notebook_params.parse(SOURCE)
    assert list(got) == ["run_dir", "steps", "rate", "progress"]
    assert [(p.default, p.kind, p.comment) for p in got.values()] == [
        ("random", str, "a run directory"),
        ([], list, ""),
        (0.5, float, "a float"),
        (True, bool, ""),
    ]
    with pytest.raises(ValueError, match="line 3 of the parameters cell is not `name = literal`"):
        notebook_params.parse(SOURCE.replace("steps = []", "steps = []\nprint(steps)"))
    with pytest.raises(ValueError, match="line 2 of the parameters cell: steps is not a literal"):
        notebook_params.parse(SOURCE.replace("steps = []", "steps = list(range(3))"))
    with pytest.raises(ValueError, match="no parameters cell"):
        notebook_params.parse("# %%\nx = 1\n")


def test_a_misspelled_name_or_a_wrong_kind_is_an_error_naming_the_field():
    ok = dict(checkpoint="runs/x", steps=[8], num_rulesets=4000, progress=False)
    assert notebook_params.check("evaluate", ok) is ok
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['checkpiont'\]; allowed: \['checkpoint', "):
        notebook_params.check("evaluate", dict(checkpiont="runs/x"))
    with pytest.raises(ValueError, match=r"steps='8' is a str; allowed: a list \(default \[\]: checkpoint batches"):
        notebook_params.check("evaluate", dict(steps="8"))
    with pytest.raises(ValueError, match="num_rulesets=True is a bool; allowed: a int"):
        notebook_params.check("evaluate", dict(num_rulesets=True))  # a bool is not a count
    with pytest.raises(ValueError, match="notebook='evalute'; allowed values: "):
        notebook_params.check("evalute", {})


def test_an_int_passes_for_a_float_and_nothing_else_does():
    p = notebook_params.Parameter("rate", 0.5, float)
    assert p.accepts(1) and p.accepts(0.25) and not p.accepts(True) and not p.accepts("1")


def test_every_plan_task_passes_and_the_notebook_checks_what_was_injected():
    for plan in plans.PLANS.values():
        for t in plans.tasks_for(plan):  # tasks_for checks each: this would raise
            assert set(t.params) <= set(notebook_params.parameters(t.notebook))
    defaults = {n: p.default for n, p in notebook_params.parameters("pretrain").items()}
    notebook_params.read_back("pretrain", defaults)
    with pytest.raises(ValueError, match="seed='0' is a str"):
        notebook_params.read_back("pretrain", dict(defaults, seed="0"))


def test_every_notebook_reads_its_parameters_back_under_its_own_name():
    for path in sorted(Path(notebook_params.NOTEBOOKS).glob("*.py")):
        assert f'task_params = notebook_params.read_back("{path.stem}", globals())' in path.read_text(), path.name


def test_a_misspelled_parameter_is_refused_when_its_task_is_built_before_papermill_runs(tmp_path, monkeypatch):
    import papermill

    ran = []
    monkeypatch.setattr(papermill, "execute_notebook", lambda *a, **k: ran.append(a))
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['sizez'\]"):  # no such task can be built
        Task("evaluate-typo", "evaluate", dict(checkpoint="random", sizez={}))
    assert ran == []


def test_a_tasks_parameters_are_a_typed_immutable_record_of_its_notebook():
    t = Task("evaluate-x", "evaluate", dict(checkpoint="random", steps=[8]))
    assert isinstance(t.params, notebook_params.TaskParams) and t.params.notebook == "evaluate"
    assert t.params.checkpoint == "random" and t.params["steps"] == [8] and dict(t.params) == {
        "checkpoint": "random", "steps": [8]}  # fmt: skip
    with pytest.raises(AttributeError, match="evaluate notebook: no parameter 'chekpoint'; allowed: "):
        t.params.chekpoint  # noqa: B018
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.params.checkpoint = "runs/x"
    assert t.params.replace(steps=[8, 16]).steps == [8, 16] and t.params.steps == [8]
    with pytest.raises(ValueError, match="steps=8 is a int; allowed: a list"):
        t.params.replace(steps=8)
    again = dataclasses.replace(t, params={**t.params, "steps": [32]})  # a dict given back is typed again
    assert isinstance(again.params, notebook_params.TaskParams) and again.params.steps == [32]
    # inside the notebook: every parameter, injected or default, as the same record
    defaults = {n: p.default for n, p in notebook_params.parameters("evaluate").items()}
    back = notebook_params.read_back("evaluate", dict(defaults, checkpoint="runs/y"))
    assert back.checkpoint == "runs/y" and set(back) == set(defaults)


def test_a_notebook_kernel_importing_the_library_says_no_iprogress_warning(tmp_path):
    """xminigrid imports tqdm.auto, which in a Jupyter kernel without ipywidgets warns "IProgress not found"
    (every inspect_run record had it): ulee_core.envs imports it without that warning, and progress.bar gives
    the text bar without it. Run in a real kernel, as the notebooks run."""
    import nbformat
    import papermill as pm

    code = "from ulee_core import envs, progress\nb = progress.bar(total=3)\nb.update(3)\nb.close()\n"
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(code)])
    nb.metadata["kernelspec"] = {"name": pipeline.KERNEL, "display_name": "Python 3", "language": "python"}
    src, out = tmp_path / "bar.ipynb", tmp_path / "bar.out.ipynb"
    nbformat.write(nb, src)
    pm.execute_notebook(src, out, kernel_name=pipeline.KERNEL, progress_bar=False, cwd=str(tmp_path))
    text = "".join(o.get("text", "") for c in nbformat.read(out, as_version=4).cells for o in c.get("outputs", []))
    assert "3/3" in text and "IProgress" not in text
