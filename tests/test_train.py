"""PPO on the functional env: a short run learns, checkpoints reload, the CLIs refuse
bad input in one line. (The short run and what uses it are in the slow suite: CI time.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import pytest

from jaxphal import envs
from jaxphal.envs import policies
from jaxphal.train import _agent, ppo
from jaxphal.train.evaluate import bootstrap_ci, evaluate, scores

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ppo")
    cfg = ppo.PPOConfig(
        env="PhalangeTrack", total_steps=64 * 32 * 100, num_envs=64, rollout=32, seed=1
    )
    result = ppo.train(cfg, out, checkpoint_every=20, progress=False, eval_episodes=0)
    return cfg, out, result


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_short_training_improves_return(short_run):
    """100 iterations (205k env steps): the episode return of the last 10 iterations is
    far above that of the first 10 (which terminate or wander: tens to hundreds). (With
    terminations charged their discounted worst continuation, 60 iterations were not
    enough: -396 to -262.)"""
    _, out, result = short_run
    ret = np.array([h["episode_return"] for h in result["history"]])
    early, late = np.nanmean(ret[:10]), np.nanmean(ret[-10:])
    assert np.isfinite(early) and np.isfinite(late)
    assert late > early + 0.5 * abs(early), (early, late)
    assert (out / "learning_curve.png").stat().st_size > 10_000
    assert (out / "metrics.csv").read_text().count("\n") == len(result["history"]) + 1


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_checkpoint_reloads(short_run):
    cfg, out, result = short_run
    model, meta = _agent.load(out / "checkpoint.eqx")
    assert meta["iteration"] == cfg.iterations and meta["ppo"]["env"] == "PhalangeTrack"
    same = jax.tree_util.tree_map(
        lambda a, b: bool(np.array_equal(a, b)),
        jax.tree_util.tree_leaves(model),
        jax.tree_util.tree_leaves(result["model"]),
    )
    assert all(same)
    env = envs.PhalangeTrack()
    obs, _ = jax.vmap(env.reset, (0, None))(
        jax.random.split(jax.random.PRNGKey(0), 8), env.default_params
    )
    act = eqx.filter_jit(lambda m, o: jax.vmap(m.act)(o))
    assert np.array_equal(np.asarray(act(model, obs)), np.asarray(act(result["model"], obs)))


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_best_policy_is_kept(short_run):
    """best.eqx holds the highest of the periodic scorings (mean action on fixed
    episodes, seed + 1), and scoring it again gives that return."""
    cfg, out, result = short_run
    scored = [h["select_return"] for h in result["history"] if np.isfinite(h["select_return"])]
    assert len(scored) == -(-cfg.iterations // cfg.select_every)  # every 25th and the last
    model, meta = _agent.load(out / "best.eqx")
    assert meta["select_return"] == max(scored)
    env = envs.PhalangeTrack()
    again = policies.rollout(
        env,
        _agent.as_policy(model),
        env.default_params,
        jax.random.PRNGKey(cfg.seed + 1),
        cfg.select_episodes,
    )["return"]
    np.testing.assert_allclose(float(np.mean(again)), max(scored), rtol=1e-9)


@pytest.mark.slow  # CI time: compiling PPO's iteration costs a minute or two
def test_select_every_zero_keeps_the_last_model(tmp_path):
    """`jaxphal train --select-every 0` scores nothing and writes the last model as
    best.eqx, the file `jaxphal evaluate` is pointed at."""
    r = _cli(
        *("train", "--env", "PhalangeReach", "--out", str(tmp_path), "--steps", "512"),
        *("--num-envs", "16", "--rollout", "16", "--select-every", "0", "--eval-episodes", "0"),
    )
    assert r.returncode == 0, r.stderr
    best, meta = _agent.load(tmp_path / "best.eqx")
    last, _ = _agent.load(tmp_path / "checkpoint.eqx")
    assert meta["ppo"]["select_every"] == 0 and meta["iteration"] == 2
    leaves = zip(jax.tree_util.tree_leaves(best), jax.tree_util.tree_leaves(last), strict=True)
    assert all(np.array_equal(a, b) for a, b in leaves)
    assert all(np.isnan(h["select_return"]) for h in meta["history"])


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_resume_continues(short_run, tmp_path):
    """--resume restores weights, optimiser and iteration count and runs the rest."""
    cfg, out, _ = short_run
    import shutil

    for name in ("checkpoint.eqx", "checkpoint.json", "optimizer.eqx"):
        shutil.copy(out / name, tmp_path / name)
    with pytest.raises(ValueError, match="different settings"):
        ppo.train(
            ppo.PPOConfig(**{**ppo.dataclasses.asdict(cfg), "lr": 1e-3}),
            tmp_path,
            resume=True,
            progress=False,
            eval_episodes=0,
        )
    meta = json.loads((tmp_path / "checkpoint.json").read_text())
    del meta["ppo"]["dt"]  # as written before PPOConfig had the field: its default holds
    (tmp_path / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="different settings"):  # and only the default
        ppo.train(
            ppo.PPOConfig(**{**ppo.dataclasses.asdict(cfg), "dt": 0.02}),
            tmp_path,
            resume=True,
            progress=False,
            eval_episodes=0,
        )
    res = ppo.train(cfg, tmp_path, resume=True, progress=False, eval_episodes=0)
    assert len(res["history"]) == cfg.iterations  # nothing left to run: same history back
    # Without best.eqx the resumed run's best is its restored model, not a fresh one.
    same = [
        np.array_equal(a, b)
        for a, b in zip(
            jax.tree_util.tree_leaves(res["best"]), jax.tree_util.tree_leaves(res["model"])
        )
    ]
    assert all(same)


@pytest.mark.slow  # CI time: three short PPO runs
def test_stop_at_ends_a_run_early_on_the_full_runs_schedule(tmp_path):
    """`stop_at` (--stop-at) ends a run after the iteration that reaches it, checkpointed
    and scored there, with the learning-rate schedule of the whole run (its iterations
    are the uninterrupted run's); --resume then takes it to the end."""
    batch = 64 * 32
    cfg = ppo.PPOConfig(
        env="PhalangeTrack", total_steps=5 * batch, num_envs=64, rollout=32, seed=1,
        select_every=2,
    )  # fmt: skip
    run = lambda out, **kw: ppo.train(  # noqa: E731
        cfg, tmp_path / out, checkpoint_every=10, progress=False, eval_episodes=0, **kw
    )
    full = run("full")
    part = run("part", stop_at=2 * batch - 5)  # within iteration 2
    assert [r["iteration"] for r in part["history"]] == [1, 2]
    assert json.loads((tmp_path / "part" / "checkpoint.json").read_text())["iteration"] == 2
    for a, b in zip(part["history"], full["history"][:2]):  # NaN where nothing was scored
        np.testing.assert_equal({**a, "wall_s": 0}, {**b, "wall_s": 0})
    assert np.isfinite(part["history"][-1]["select_return"])  # scored at the stop
    rest = run("part", resume=True)
    assert [r["iteration"] for r in rest["history"]] == [1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match=r"^stop_at: must be in \[num_envs x rollout, total"):
        run("bad", stop_at=6 * batch)


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_init_starts_from_the_checkpoint(short_run, tmp_path):
    """`init` starts a run from a checkpoint's network and normaliser: after one
    iteration at a learning rate too small to move a float32 weight, the weights are
    the checkpoint's and the normaliser has counted one more batch on top of its own."""
    cfg, out, _ = short_run
    start, _ = _agent.load(out / "checkpoint.eqx")
    one = ppo.PPOConfig(
        env=cfg.env, total_steps=64 * 32, num_envs=64, rollout=32, lr=1e-12, select_every=0,
        init=str(out / "checkpoint.eqx"),
    )  # fmt: skip
    res = ppo.train(one, tmp_path, progress=False, eval_episodes=0)
    nets = lambda m: jax.tree_util.tree_leaves(
        eqx.filter((m.actor, m.critic, m.log_std), eqx.is_array)
    )  # noqa: E731
    assert all(
        np.allclose(a, b, rtol=0, atol=1e-7) for a, b in zip(nets(res["model"]), nets(start))
    )
    assert float(res["model"].norm.count) == pytest.approx(float(start.norm.count) + 64 * 32)
    meta = _agent.load(tmp_path / "best.eqx")[1]
    assert meta["ppo"]["init"] == one.init
    # Its training cost counts the run it started from (the short run's whole history).
    before, own = short_run[2]["history"][-1], res["history"][-1]
    assert meta["init_cost"] == {k: before[k] for k in ("wall_s", "env_steps")}
    assert ppo.run_cost(meta)["env_steps"] == before["env_steps"] + own["env_steps"]


def test_init_refuses_a_checkpoint_of_another_shape(tmp_path):
    """A checkpoint whose network does not fit the env is a one-line error naming init."""
    acfg = _agent.AgentConfig(obs_size=3, num_actions=2)
    path = tmp_path / "other.eqx"
    _agent.save(path, _agent.ActorCritic(acfg, jax.random.PRNGKey(0)), {"agent": acfg.__dict__})
    cfg = ppo.PPOConfig(env="PhalangeReach", init=str(path))
    with pytest.raises(ValueError, match=r"^init: .*other.eqx: its agent has obs_size 3 \(this"):
        ppo.train(cfg, tmp_path / "run", progress=False, eval_episodes=0)
    assert not (tmp_path / "run").exists()  # refused before anything was written


@pytest.mark.slow
def test_trained_policy_beats_zero_and_random(short_run):
    _, _, result = short_run
    env = envs.PhalangeTrack()
    rows = evaluate(
        env,
        env.default_params,
        {"ppo": _agent.as_policy(result["model"])},
        episodes=4,
        baselines=("zero", "random"),
    )
    assert rows["ppo"]["return_mean"] > 0.5 * rows["zero"]["return_mean"]
    assert rows["ppo"]["return_mean"] > 0.5 * rows["random"]["return_mean"]


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "jaxphal", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("gamma", 1.0, "gamma: must be in (0, 1), got 1.0"),
        ("lr", 0.0, "lr: must be > 0, got 0.0"),
        ("lr", float("inf"), "lr: must be > 0, got inf"),
        ("minibatches", 0, "minibatches: must be >= 1, got 0"),
        ("seed", -1, "seed: must be in [0, 2**32), got -1"),
        ("env", "Nope", "env: expected one of FingerPose, "),
        ("total_steps", 100, "total_steps: must be >= num_envs x rollout = 4096, got 100"),
        ("minibatches", 3, "num_envs x rollout: must be divisible by minibatches = 3"),
        ("dt", 0.0025, "dt: must be a whole multiple of PhalangeTrack's 5 ms substep"),
    ],
)
def test_training_configs_refuse_bad_values_in_one_line(field, value, message):
    with pytest.raises(ValueError) as e:
        ppo.PPOConfig(**{field: value})
    assert str(e.value).startswith(message) and "\n" not in str(e.value), str(e.value)
    from jaxphal.train.sb3 import SB3Config

    with pytest.raises(ValueError, match=r"^seed: must be in \[0, 2\*\*32\), got -1$"):
        SB3Config(seed=-1)
    with pytest.raises(ValueError, match="^checkpoint_every: must be >= 1 iteration, got 0$"):
        ppo.train(ppo.PPOConfig(), "unused", checkpoint_every=0)


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_cli_help(command):
    r = _cli(command, "--help")
    assert r.returncode == 0 and "usage" in r.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (("train", "--out", "x", "--steps", "-5"), "--steps: must be > 0"),
        (("train", "--out", "x", "--env", "Nope"), "--env: expected one of"),
        (("train", "--env", "PhalangeTrack"), "--out"),
        (("train", "--out", "x", "--num-envs", "3", "--rollout", "3"), "must be divisible by 4"),
        (("evaluate", "--checkpoint", "no/such.eqx"), "not found"),
        (("evaluate", "--env", "PhalangeReach", "--episodes", "0"), "--episodes: must be > 0"),
        (("evaluate",), "--env: required"),
        (("train", "--out", "x", "--dt", "0.003"), "--dt: must be a whole multiple of Phal"),
        (("train", "--out", "x", "--gamma", "1"), "--gamma: must be in (0, 1), got 1.0"),
        (("train", "--out", "x", "--reward-scale", "0"), "--reward-scale: must be > 0"),
        (("train", "--out", "x", "--select-every", "-1"), "--select-every: must be >= 0"),
        (("train", "--out", "x", "--stop-at", "100"), "--stop-at: must be in [--num-envs x"),
        (("train", "--out", "x", "--init", "no/such.eqx"), "--init: no/such.eqx: not a check"),
    ],
)
def test_cli_bad_input_one_line(args, message):
    r = _cli(*args)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("task", ["PhalangeTrack", "PhalangeReach"])
def test_shipped_training_run_beats_the_pd_cns(tmp_path, task):
    """docs/rl.md's claims for the seed-0 run (3M env steps, ~5 min each) on the 64
    evaluation episodes: a tip error below the paper's PD CNS's; on Track also a
    higher return and no termination; on Reach, where every seed of five terminated 1-2
    episodes of 64, at most 5 % terminated and a return far above holding still."""
    result = ppo.train(ppo.PPOConfig(env=task), tmp_path, progress=False, eval_episodes=64)
    rows = result["eval"]
    assert rows["ppo"]["tip_error_mm_mean"] < rows["pd_cns"]["tip_error_mm_mean"], rows
    if task == "PhalangeTrack":
        assert rows["ppo"]["terminated_mean"] == 0.0
        assert rows["ppo"]["return_mean"] > rows["pd_cns"]["return_mean"], rows
    else:
        assert rows["ppo"]["terminated_mean"] <= 0.05
        assert rows["ppo"]["return_mean"] > rows["pretension"]["return_mean"] / 4, rows


@pytest.mark.slow
@pytest.mark.parametrize("task", ["FingerPose", "FingerReach", "FingerTrack"])
def test_ppo_beats_the_pd_cns_and_zero_on_each_finger_task(tmp_path, task):
    """docs/rl.md's finger claim: over at least 5 training seeds, each scored on the 64
    fixed episodes by `jaxphal evaluate`, PPO's mean return is above the PD CNS's and the
    zero policy's. The runs, $JAXPHAL_FINGER_RUNS/<task>/seed<K>/best.eqx, are trained
    beforehand (docs/rl.md, "The finger tasks over five seeds")."""
    runs = os.environ.get("JAXPHAL_FINGER_RUNS")
    if not runs:
        pytest.skip(
            "needs the finger runs of docs/rl.md (~3 core-hours per seed): "
            "set JAXPHAL_FINGER_RUNS=DIR with DIR/<task>/seed<K>/best.eqx"
        )
    checkpoints = sorted(map(str, Path(runs, task).glob("seed*/best.eqx")))
    assert len(checkpoints) >= 5, f"{task}: {len(checkpoints)} seeds in {runs}, want 5"
    out = tmp_path / "eval.json"
    r = _cli("evaluate", "--checkpoint", *checkpoints, "--episodes", "64", "--json", str(out),
             timeout=3600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())
    assert rows["ppo"]["seeds"] == len(checkpoints) and rows["ppo"]["episodes"] == 64
    assert rows["ppo"]["return_mean"] > rows["pd_cns"]["return_mean"], rows["pd_cns"]
    assert rows["ppo"]["return_mean"] > rows["zero"]["return_mean"], rows["zero"]


def test_terminating_never_beats_the_worst_continuation_in_ppo_returns():
    """A constructed case: with an error cap of 0 the worst continuation is realisable
    (every activation at 1 costs exactly the termination rate each step). Its discounted
    return, summed from the env's rewards, is the lowest any continuation can score, and
    the trainer's reward for terminating on the first step (a non-finite action) must not
    exceed it; it equals it, so the charge is no larger than it has to be either."""
    env = envs.PhalangeTrack()
    params = eqx.tree_at(lambda p: p.error_cap, env.default_params, jax.numpy.asarray(0.0))
    gamma = ppo.PPOConfig().gamma
    _, s = env.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(env.step_env)

    def body(state, _):
        _, state, r, term, trunc, _ = env.step_env(None, state, jax.numpy.ones(4), params)
        return state, (r, term)

    n = int(env.num_steps(params))
    _, (rewards, term) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(s)
    assert not np.asarray(term).any()
    worst = float(np.sum(np.asarray(rewards) * gamma ** np.arange(len(rewards))))
    _, _, r, term, _, info = step(None, s, jax.numpy.full(4, np.nan), params)
    assert bool(term)
    shaped = float(ppo.discounted_reward(env, params, gamma, r, term, info))
    assert shaped <= worst + 1e-12 * abs(worst)
    np.testing.assert_allclose(shaped, worst, rtol=1e-9)


def test_bootstrap_one_seed_is_scipys_percentile_bootstrap():
    """With one seed the stratified interval is the ordinary bootstrap over episodes:
    scipy's percentile interval of the mean, to Monte Carlo precision."""
    from scipy import stats

    x = np.random.default_rng(3).gamma(2.0, 1.5, 64)
    lo, hi = bootstrap_ci(x[None], resamples=20_000)
    ref = stats.bootstrap((x,), np.mean, n_resamples=20_000, method="percentile", rng=1)
    width = hi - lo
    assert lo < x.mean() < hi
    np.testing.assert_allclose([lo, hi], ref.confidence_interval, atol=0.05 * width)


def test_bootstrap_counts_the_spread_between_seeds():
    """Five seeds whose episode means differ: the stratified interval is wider than the
    one that pools all episodes as if from one seed, and no spread gives no width."""
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 1.0, (5, 64)) + 3.0 * rng.normal(size=(5, 1))
    lo, hi = bootstrap_ci(x)
    plo, phi = bootstrap_ci(x.reshape(1, -1))
    assert lo < x.mean() < hi and hi - lo > 2 * (phi - plo)
    assert bootstrap_ci(np.full((5, 64), 2.5)) == (2.5, 2.5)


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_evaluate_refuses_checkpoints_of_different_envs(short_run, tmp_path):
    _, out, _ = short_run
    other = tmp_path / "reach.eqx"
    other.write_bytes((out / "checkpoint.eqx").read_bytes())
    meta = json.loads((out / "checkpoint.json").read_text())
    meta["ppo"]["env"] = "PhalangeReach"
    other.with_suffix(".json").write_text(json.dumps(meta))
    r = _cli("evaluate", "--checkpoint", str(out / "checkpoint.eqx"), str(other))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().endswith("one env per evaluation"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = _cli("evaluate", "--checkpoint", str(out / "checkpoint.eqx"), "--env", "PhalangeReach")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().endswith("trained on PhalangeTrack, got 'PhalangeReach'"), r.stderr
    meta["ppo"].update(env="PhalangeTrack", dt=0.02)  # the same env at another interval
    other.with_suffix(".json").write_text(json.dumps(meta))
    r = _cli("evaluate", "--checkpoint", str(out / "checkpoint.eqx"), str(other))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "trained at different control intervals [0.02, None]" in r.stderr, r.stderr


@pytest.mark.slow  # CI time: the short PPO run (or two rollouts) costs minutes
def test_a_single_policy_is_one_seed():
    """A policy given alone is one seed, scored on the episodes its baseline twin gets
    (0.1 s episodes, to stay cheap)."""
    env = envs.PhalangeTrack()
    params = env.make_params(horizon=0.1)
    rows = evaluate(env, params, {"one": policies.pretension()}, 3, baselines=("pretension",))
    assert rows["one"]["seeds"] == 1 and rows["one"]["episodes"] == 3
    assert rows["one"]["return_mean"] == rows["pretension"]["return_mean"]
    assert rows["one"]["return_ci"] == rows["pretension"]["return_ci"]
    assert rows["one"]["return_per_seed"] == [rows["one"]["return_mean"]]


@pytest.mark.slow
def test_scores_stack_one_row_per_seed():
    """An agent of two "seeds" (the zero and the pre-tension policy) scores, seed by seed,
    what each scores as a baseline on the same episodes."""
    env = envs.PhalangeTrack()
    params = env.make_params(horizon=0.1)
    pols = [policies.zero(), policies.pretension()]
    got = scores(env, params, {"two": pols}, 3, baselines=("zero", "pretension"))
    for k in ("return", "terminated", "tip_error_mm"):
        assert got["two"][k].shape == (2, 3)
        np.testing.assert_array_equal(got["two"][k][0], got["zero"][k][0])
        np.testing.assert_array_equal(got["two"][k][1], got["pretension"][k][0])


def test_sb3_options_and_missing_sb3_are_one_line_errors(tmp_path):
    """--algo sb3 refuses jaxphal-PPO options, and names the extra when SB3 is missing
    (a stub package that fails to import stands in for an environment without it)."""
    for option, value in (("--num-envs", "8"), ("--gamma", "0")):  # a 0 is given too
        r = _cli("train", "--algo", "sb3", "--out", str(tmp_path / "a"), option, value)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert f"{option}: an option of --algo ppo" in r.stderr, r.stderr
    stub = tmp_path / "stub" / "stable_baselines3"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("raise ImportError('no stable_baselines3 here')\n")
    r = subprocess.run(
        [sys.executable, "-m", "jaxphal", "train", "--algo", "sb3", "--out", str(tmp_path / "b")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**__import__("os").environ, "PYTHONPATH": str(stub.parent)},
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "pip install 'jaxphal[sb3]'" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_sb3_policy_in_a_rollout_acts_as_in_the_gymnasium_env():
    """An SB3 model scored through `sb3.as_policy` inside the functional env takes the
    steps it takes in the Gymnasium env: the same observations for 30 steps from the
    same start (an untrained PPO; its deterministic action)."""
    pytest.importorskip("stable_baselines3", reason="the sb3 extra is not installed")
    import gymnasium as gym
    from stable_baselines3 import PPO

    from jaxphal.train import sb3

    genv = gym.make("jaxphal/PhalangeTrack-v0")
    model = PPO("MlpPolicy", genv, seed=0, device="cpu")
    obs, _ = genv.reset(seed=3)
    fenv, params = genv.unwrapped.env, genv.unwrapped.params
    state = genv.unwrapped.state
    pol = sb3.as_policy(model)
    step = jax.jit(
        lambda s, o: fenv.step_env(None, s, pol.act(None, (), o, s, params)[0], params)[:2]
    )
    fobs = fenv.observe(state, params)
    for _ in range(30):
        np.testing.assert_array_equal(obs, np.asarray(fobs, np.float32))
        obs, *_ = genv.step(model.predict(obs, deterministic=True)[0])
        fobs, state = step(state, fobs)


@pytest.mark.slow
def test_sb3_ppo_defaults_learn_the_tracking_task(tmp_path):
    """The README's reference point: SB3's PPO with its default hyper-parameters, 100k
    env steps on PhalangeTrack (~7 min here), ends with a third of the zero policy's and
    random's cost on 16 fixed episodes, and without a termination in most of them.
    (Skipped without the sb3 extra.)"""
    pytest.importorskip("stable_baselines3", reason="the sb3 extra is not installed")
    from jaxphal.train import sb3

    sb3.learn(sb3.SB3Config("PhalangeTrack", 100_000, 0), tmp_path, progress=False)
    model, run = sb3.load(tmp_path / "model.zip")
    assert run["history"][-1]["env_steps"] >= 100_000
    env = envs.PhalangeTrack()
    rows = evaluate(
        env, env.default_params, {"sb3": sb3.as_policy(model)}, 16, baselines=("zero", "random")
    )
    ret = rows["sb3"]["return_mean"]
    assert ret > rows["zero"]["return_mean"] / 3 and ret > rows["random"]["return_mean"] / 3, rows
    assert rows["sb3"]["terminated_mean"] <= 0.25, rows
