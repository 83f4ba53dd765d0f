"""A method added from this test module alone (docs/architecture.md, "How to add a method"): one registry record
and one module with the implementation interface. Configured, trained, resumed, evaluated into valid results,
planned and listed without a line of the package naming it."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ulee_core import config, driver, estimates, evaluate, figures, plans, registry, results
from ulee_core.methods import extrinsic_ppo

# ---- the toy method: its module is this one ---------------------------------------------------------------------
# The implementation interface (ulee_core.registry): a meta-learner trained by the shared PPO batch, under its
# own name and with its own record. What the test shows is that nothing else has to learn the name.


def init_state(cfg, train_bench, eval_bench, key, pretrained=None):
    return extrinsic_ppo.init_state(cfg, train_bench, eval_bench, key, pretrained)


def make_batch_fn(cfg):
    return extrinsic_ppo.make_batch_fn(cfg)


TOY = registry.Method("toy", "Toy", __name__, "meta", "lifetime", 0.02, "#000000", pretraining=True)


@pytest.fixture
def toy():
    registry.register(TOY)
    yield TOY
    registry.unregister(TOY.name)


def test_a_registered_method_is_configured_trained_and_evaluated(toy, tmp_path):
    cfg = config.preset("toy", "tiny", total_steps=2 * 4 * 64)
    # the record's facts reach the config: its entropy coefficient, encoder and memory
    assert cfg.ppo.ent_coef == 0.02 and cfg.network.encoder == "meta" and cfg.memory_mode == "lifetime"
    assert cfg.variant == "" and cfg.env_steps_per_batch == cfg.steps_per_batch == 4 * 64
    metrics = driver.train(cfg, tmp_path / "run", progress=False, log=lambda *_: None)
    assert list(metrics.batch) == [1, 2] and np.isfinite(metrics["ppo/loss"]).all()
    # resumes (nothing to do) from its own config.json: from_dict rebuilt every nested config
    again = driver.train(cfg, tmp_path / "run", progress=False, log=lambda *_: None)
    assert again.equals(metrics)

    who = evaluate.from_checkpoint(tmp_path / "run")
    assert who.ident["method"] == "toy" and who.ident["train_steps"] == 2 * 4 * 64
    df = evaluate.evaluate("exploration", who, runs=4, episodes=3, progress=False, log=lambda *_: None)
    assert len(df) == 4 * 3 and set(df.method) == {"toy"}
    results.validate(df)  # a valid results frame: the schema reads the registry, not a frozen copy of it
    path = evaluate.save(df, tmp_path / "results", who, "exploration", wall_seconds=1.0)
    assert path.name.startswith("toy_") and results.load(tmp_path / "results", method="toy").shape[0] == 12
    assert figures.label("toy", "f_counts") == "Toy" and figures.palette(["Toy"]) == {"Toy": "#000000"}


def test_a_registered_method_is_planned_and_listed(toy):
    with pytest.raises(ValueError, match="start from pre-training runs the plan does not have"):
        dataclasses.replace(plans.PLANS["tiny"], pretraining=(plans.Pretraining("toy"),))  # Fig. 4/5's sources
    toy_only = dict(pretraining=(plans.Pretraining("toy"),), finetune=False, meta_from=())
    plan = dataclasses.replace(plans.PLANS["tiny"], **toy_only)
    tasks = plans.tasks_for(plan)
    names = [t.name for t in tasks]
    assert "pretrain-toy-f_counts-seed0" in names and "evaluate-toy-f_counts-seed0" in names
    pre = tasks[names.index("pretrain-toy-f_counts-seed0")]
    assert pre.params["method"] == "toy" and pre.params["overrides"] == {}
    listing = "\n".join(estimates.listing(plan, tasks))  # an unmeasured method is estimated at RL2's rate
    assert "pretrain-toy-f_counts-seed0" in listing and "total" in listing


def test_registering_twice_or_without_a_module_is_refused(toy):
    with pytest.raises(ValueError, match="already registered"):
        registry.register(TOY)
    with pytest.raises(ValueError, match="module"):
        registry.register(dataclasses.replace(TOY, name="toy2", module=""))
    registry.unregister("toy")
    with pytest.raises(ValueError, match="unknown method 'toy'"):
        config.preset("toy", "tiny")


def test_a_ulee_run_of_another_predictor_schedule_says_it_in_its_variant():
    from ulee_core import config as config

    cpu = config.preset("ulee", "cpu")
    assert cpu.variant == "adversarial+bounded" == config.MAIN_ULEE  # the preset's own schedule: the plain name
    # step 18's pick, S5 (docs/deviations.md 25): buffer 10 batches, 2 epochs, minibatch 16, every 5th env held out
    assert cpu.ulee.predictor_schedule == config.preset_schedule("cpu") == "buffer10-epochs2-mb16-holdout5"
    assert config.preset_schedule("paper") == "buffer5-epochs2-mb256"  # the paper's, no held-out slice
    other = config.preset("ulee", "cpu", **{"ulee.predictor_epochs": 1})
    assert other.variant == "adversarial+bounded+dp-buffer10-epochs1-mb16-holdout5"
    uniform = config.preset("ulee", "cpu", **{"ulee.sampling": "uniform", "ulee.buffer_batches": 5})
    assert uniform.variant == "adversarial+uniform+dp-buffer5-epochs2-mb16-holdout5"
    old = config.preset("ulee", "cpu", **config.parse_schedule(config.OLD_CPU_SCHEDULE))  # steps 13-17's runs
    assert old.variant == "adversarial+bounded+dp-buffer10-epochs4-mb8" and old.ulee.predictor_holdout == 0
    assert config.split_schedule(old.variant) == ("adversarial+bounded", "buffer10-epochs4-mb8")
    assert config.split_schedule("adversarial+bounded+sed") == ("adversarial+bounded+sed", "")
    for cfg in (other, uniform):  # the name selects the run again: variant -> overrides -> the same config
        again = config.preset("ulee", "cpu", **config.variant_overrides("ulee", cfg.variant))
        assert again == cfg and again.variant == cfg.variant
    assert config.variant_overrides("ulee", "random+uniform+sed+dp-buffer5-epochs2-mb64") == {
        "ulee.goal_search": "random",
        "ulee.sampling": "uniform",
        "ulee.difficulty": "sed",
        "ulee.buffer_batches": 5,
        "ulee.predictor_epochs": 2,
        "ulee.predictor_minibatch": 64,
        "ulee.predictor_holdout": 0,
    }
    # the same schedule is the plain name at one preset and a named variant at another
    cpu_schedule = {"ulee.predictor_minibatch": 8, "ulee.buffer_batches": 10, "ulee.predictor_epochs": 4}
    assert config.preset("ulee", "paper", **cpu_schedule).variant.endswith("+dp-buffer10-epochs4-mb8")
    with pytest.raises(ValueError, match="predictor schedule 'buffer10-e4'"):
        config.variant_overrides("ulee", "adversarial+bounded+dp-buffer10-e4")
    with pytest.raises(ValueError, match="expected goal_search"):
        config.variant_overrides("ulee", "adversarial+dp-buffer10-epochs4-mb8")


def test_a_plan_names_a_predictor_schedule_variant_only_when_it_is_not_the_presets():
    import dataclasses

    from ulee_core import plans

    cpu = plans.PLANS["cpu"]
    old = plans.Pretraining("ulee", ablation="adversarial+bounded+dp-buffer5-epochs2-mb8", extend_to=(96,))
    tasks = {t.name: t for t in plans.tasks_for(dataclasses.replace(cpu, pretraining=(*cpu.pretraining, old)))}
    t = tasks["pretrain-ulee-adversarial-bounded-dp-buffer5-epochs2-mb8-f_counts-seed0"]
    assert t.params["overrides"]["ulee.buffer_batches"] == 5 and t.params["overrides"]["ulee.predictor_holdout"] == 0
    assert t.outputs[0].key.ablation == "adversarial+bounded+dp-buffer5-epochs2-mb8"  # its own results key
    with pytest.raises(ValueError, match="names the preset's own predictor schedule"):
        own = plans.Pretraining("ulee", ablation="adversarial+bounded+dp-buffer10-epochs2-mb16-holdout5")
        dataclasses.replace(cpu, pretraining=(*cpu.pretraining, own))


def test_the_random_policy_is_named_by_the_registry_only():
    """Every comparison with the random policy reads registry.RANDOM, so renaming it is one edit. config.py's
    "random" is the Goal-search mode (uniform actions), another thing."""
    import ast
    from pathlib import Path

    root = Path(registry.__file__).parent
    found = []
    for path in sorted(root.rglob("*.py")):
        if path.name in ("registry.py", "config.py"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value == "random":
                found.append(f"{path.relative_to(root)}:{node.lineno}")
    assert found == []


def test_run_directories_are_named_in_one_place_as_the_committed_runs_are():
    # the names of the cpu runs behind the committed results and the shipped checkpoints (hand-written here)
    assert registry.run_path("runs", "cpu", "x") == Path("runs") / "cpu" / "x"
    pre = registry.run_dir_name("ulee", "adversarial+bounded", "f_counts", "4rooms-trivial", 2)
    assert pre == "ulee-adversarial-bounded-f_counts-4rooms-trivial-seed2"
    assert registry.run_dir_name("diayn", "", "f_grid", "4rooms-small", 0) == "diayn-base-f_grid-4rooms-small-seed0"
    scratch = registry.finetune_dir_name("fixed", "ppo", "", -1, "4rooms-trivial", 1)
    assert scratch == "fixed-ppo-scratch-4rooms-trivial-seed1"
    src = "runs/cpu/ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0"
    assert registry.finetune_dir_name("meta", "rl2", src, 96, "4rooms-trivial", 0) == (
        "meta-rl2-ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0-b96-4rooms-trivial-seed0"
    )
    assert registry.finetune_dir_name("fixed", "finetune_meta", src, -1, "4rooms-trivial", 0).startswith(
        "fixed-finetune_meta-ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0-4rooms"
    )
