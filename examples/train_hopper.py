"""
Train QProp (conservative, trust-region update) on Hopper-v5, evaluate it along the way and plot the learning curve.

    python examples/train_hopper.py                     # 200k steps, about 3 minutes on two cores
    python examples/train_hopper.py --no-async-critic   # the critic in the main process (Algorithm 1's order)
    python examples/train_hopper.py --timesteps 1000000 --eta-mode standard
    python examples/train_hopper.py --nu auto           # the automatic nu of docs/benchmarks/auto_nu.md (biased)

Writes the model, its VecNormalize statistics, the evaluations and a PNG learning curve to --output.
"""

import argparse
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_qprop import QProp


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """:return: the example's command line (default: ``sys.argv[1:]``)"""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--timesteps", type=int, default=200_000)
    eta_modes = ["conservative", "aggressive", "standard", "optimal", "none"]
    parser.add_argument("--eta-mode", default="conservative", choices=eta_modes)
    parser.add_argument("--policy-update", default="trpo", choices=["trpo", "adam"])
    parser.add_argument(
        "--nu",
        type=lambda text: text if text == "auto" else float(text),
        default=0.0,
        help="weight of the critic's deterministic gradient on replay states (0: the paper's Q-Prop; 'auto': chosen "
        "every iteration; any nu != 0 is biased, see docs/qprop.md)",
    )
    parser.add_argument(
        "--async-critic",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="train the critic in a process of its own while the next batch is collected (one batch of lag; it pays "
        "with a second core, see docs/qprop.md)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-freq", type=int, default=10_000)
    parser.add_argument("--output", type=Path, default=Path("runs/hopper"))
    parser.add_argument("--tensorboard", action="store_true", help="also log to tensorboard (needs tensorboard installed)")
    return parser.parse_args(argv)


def make_model(args: argparse.Namespace) -> tuple[QProp, VecNormalize]:
    """:return: the example's model on its training env, and the evaluation env"""
    # The settings of hyperparams/qprop.yml for MuJoCo: the trust-region settings are rl-zoo3's tuned TRPO values,
    # and the critic's are the paper's (see docs/benchmarks/results.md for the comparison with the paper's batch of 1000).
    # The estimator is the paper's (nu = 0, and QProp's class default eta_mode, the paper's "conservative") unless
    # --nu or --eta-mode is given; hyperparams/qprop.yml runs eta_mode "optimal" (docs/benchmarks/optimal_eta.md).
    env = VecNormalize(make_vec_env(args.env, n_envs=2, seed=args.seed), gamma=0.99)
    eval_env = VecNormalize(make_vec_env(args.env, n_envs=1, seed=args.seed + 1000), training=False, norm_reward=False)
    model = QProp(
        "MlpPolicy",
        env,
        n_steps=1024,  # per env: batches of 2048 transitions
        gae_lambda=0.95,
        cg_max_steps=25,
        cg_damping=0.1,
        n_value_updates=20,
        learning_starts=5000,
        eta_mode=args.eta_mode,
        policy_update=args.policy_update,
        # with nu != 0, as measured in docs/benchmarks/auto_nu.md: nu weighs the mean network only, and the step's
        # KL is bounded on the replay states too (docs/benchmarks/auto_nu.md)
        nu=args.nu,
        interpolate_log_std=args.nu == 0,
        replay_trust_region=args.nu != 0,
        # with a second core the critic trains while the next batch is collected (docs/benchmarks/speed.md); CPU only
        async_critic=args.async_critic,
        device="cpu",
        seed=args.seed,
        verbose=1,
        tensorboard_log=str(args.output / "tb") if args.tensorboard else None,
    )
    return model, eval_env


def main() -> None:
    args = parse_args()
    th.set_num_threads(1)
    args.output.mkdir(parents=True, exist_ok=True)
    model, eval_env = make_model(args)
    env = model.get_env()
    assert isinstance(env, VecNormalize)
    # EvalCallback syncs the VecNormalize statistics of the training env into the eval env.
    eval_callback = EvalCallback(
        eval_env,
        eval_freq=max(args.eval_freq // env.num_envs, 1),
        n_eval_episodes=5,
        log_path=str(args.output),
        best_model_save_path=None,
    )
    model.learn(args.timesteps, callback=eval_callback, progress_bar=False)
    model.save(args.output / "qprop_model")
    env.save(str(args.output / "vecnormalize.pkl"))

    evaluations = np.load(args.output / "evaluations.npz")
    steps, returns = evaluations["timesteps"], evaluations["results"].mean(axis=1)
    print(f"\n{args.env}: evaluation return (mean of 5 episodes, deterministic policy)")
    for step, value in zip(steps, returns, strict=True):
        print(f"  {step:>9d} steps  {value:8.1f}")
    print(f"best {returns.max():.1f}, final {returns[-1]:.1f}; model and curve in {args.output}/")

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    spread = evaluations["results"].std(axis=1)
    ax.plot(steps, returns, label=f"QProp ({args.eta_mode}, {args.policy_update})")
    ax.fill_between(steps, returns - spread, returns + spread, alpha=0.3)
    ax.set(xlabel="environment steps", ylabel="evaluation return", title=args.env)
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.output / "learning_curve.png", dpi=100)
    print(f"learning curve: {args.output / 'learning_curve.png'}")


if __name__ == "__main__":
    main()
