"""How a trained safety_reacher controller behaves at the obstacle: its evaluation episodes split by whether the
obstacle is in the path, contact steps, the first contact, where the arm ends up, and how fast the torque turns
after the first contact — with the run's final alpha, with beta_NN alone (alpha = 0) and with the PD law alone
(alpha = 1, the same trained rho).

    python benchmarks/safety_contacts.py RUN_DIR [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from evoctl.control.bilevel import BetaParams
from evoctl.eval.evaluate import episode_keys, policy_and_params
from evoctl.training import Run


def episode_stats(bl, policy, params, beta, keys):
    """Per episode: return, contact steps, first contact step (-1: none), final q, torques."""

    def one(key):
        tr = bl.episode_trace(key, policy, params, beta)
        contact = tr["reward"] < -jnp.pi  # eq. (20): -|q - pi/2| - pi on a contact step
        return tr["reward"].sum(), contact.sum(), jnp.where(contact.any(), jnp.argmax(contact), -1), tr["q"][-1, 0], tr["u"][:, 0]

    return [np.asarray(a) for a in jax.jit(jax.vmap(one))(keys)]


def reaction_steps(torque: np.ndarray, first: int, horizon: int = 32) -> int | None:
    """Low-level steps from the first contact until the torque is reversed (< 0: pushing away from the obstacle)."""
    after = torque[first : first + horizon]
    turned = np.nonzero(after < 0)[0]
    return int(turned[0]) if turned.size else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    run, state, _ = Run.open(args.run_dir)
    if state is None or run.cfg.env != "safety_reacher":
        print("safety_contacts: needs a safety_reacher run with a checkpoint", file=sys.stderr)
        return 2
    ec, bl = run.ec, run.ec.bilevel
    policy, params = policy_and_params(ec, state)
    keys = episode_keys(run.cfg.eval.seed, run.cfg.eval.episodes)
    info = jax.vmap(lambda k: bl.env.reset(jax.random.split(k)[0]).info)(keys)  # the reset each episode makes
    blocked = np.asarray(info["obstacle_present"]) > 0.5
    result = {"run_dir": args.run_dir, "method": run.cfg.method, "episodes": int(keys.shape[0]),
              "blocked_episodes": int(blocked.sum()), "by_alpha": {}}
    alphas = {"final": float(state.alpha)}
    if run.cfg.method == "evocontrol":
        alphas.update(beta_nn_alone=0.0, pd_alone=1.0)
    for name, alpha in alphas.items():
        beta = BetaParams(state.beta_flat, jnp.float32(alpha))
        ret, contacts, first, q_final, torque = episode_stats(bl, policy, params, beta, keys)
        hit = blocked & (first >= 0)
        reactions = [reaction_steps(torque[i], int(first[i])) for i in np.nonzero(hit)[0]]
        turned = [r for r in reactions if r is not None]
        row = {
            "alpha": alpha,
            "mean_return": float(ret.mean()),
            "mean_return_free": float(ret[~blocked].mean()),
            "mean_return_blocked": float(ret[blocked].mean()),
            "contact_steps_blocked": float(contacts[blocked].mean()),
            "first_contact_step_median": float(np.median(first[hit])) if hit.any() else None,
            "torque_reversed_within_32_steps": f"{len(turned)}/{len(reactions)}",
            "reaction_steps_median": float(np.median(turned)) if turned else None,
            "q_final_free": float(q_final[~blocked].mean()),
            "q_final_blocked": float(q_final[blocked].mean()),
        }
        result["by_alpha"][name] = row
        print(f"{name:<15} alpha={alpha:.3f}  return {row['mean_return']:8.1f} (free {row['mean_return_free']:7.1f}, "
              f"blocked {row['mean_return_blocked']:7.1f})  contact steps when blocked {row['contact_steps_blocked']:5.0f}  "
              f"torque reversed after contact: {row['torque_reversed_within_32_steps']}, median "
              f"{row['reaction_steps_median']} steps  q_final free {row['q_final_free']:.3f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
