"""The local update of the paper's adversarial baselines GAIL and ACIL (section 4.2.1).

Each step of a local epoch takes one batch of the site's expert segments, as BC's does,
and

1. plays the current policy for ``model.rollouts`` episodes in the source's dynamics
   (``SourceData.dynamics``), from the world's public initial distribution: the rollouts
   read no private data, only the policy (itself the federation's average);
2. trains the discriminator D(s, a) = P(expert | s, a) with the logistic loss, the batch's
   expert steps against every generated step; ACIL also trains its cooperative
   discriminator C(s, a) = P(policy | s, a) on the generated steps against as many steps
   of the site's negative trajectories (stays that ended in death), drawn at random;
3. takes a policy-gradient step (REINFORCE) on the generated episodes with the reward

       GAIL: r(s, a) = -log(1 - D(s, a))
       ACIL: r(s, a) = -log(1 - D(s, a)) + log C(s, a)

   (ACIL's second term is near 0 where a step looks nothing like a negative one, and very
   negative where it does: the policy is pulled to the expert and pushed from the
   negatives, Wang et al. 2020). Its advantage is the discounted reward-to-go
   (``model.discount``) minus its mean over the batch's steps (the baseline), divided by
   their standard deviation.

Under DP ``fedskill.dp_client.PrivateTrainer`` runs the same three parts with DP-SGD on
the discriminators' terms that read the site's data (``discriminator_unit_losses``), per
privacy unit: GAIL's D learns every unit as the expert's; ACIL's D learns a positive unit
as the expert's and its C a negative unit as "not the policy's". Without DP, ACIL's C
draws its negative steps at random from the site's negatives, as many as the batch has
expert steps; under DP the negative units of each Poisson sample take their place, so
that each trajectory is in one term of one step's sample at most, as the accountant
assumes.

The three losses touch disjoint parameters (the rewards are detached), so one Adam step on
their sum is the three updates at once, the policy's with its own, smaller step
(``model.policy_lr``; measured: at ``federation.lr`` the policy gradient's noise, before
the discriminator tells the two sides apart, throws the policy from one action to
another). FedProx's term is added as for the other kinds by ``fedskill.local_update.local_update``.
The discriminators are federated with the policy: they are part of the shared weights W.

Our own code rather than the ``imitation`` library: its GAIL trains through a
stable-baselines3 learner and gymnasium environments for a number of timesteps, which
would have to be re-entered round by round with W^g loaded into both networks, and offers
no per-unit gradient path for DP-SGD; the whole algorithm here is one page of torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from fedskill.config import ModelConfig
from fedskill.data.segments import SegmentSet, UnitBatch, segment_trajectories
from fedskill.data.types import DIED, SURVIVED, Dynamics, Trajectory
from fedskill.model import ACILModel, GAILModel


@dataclass(frozen=True)
class Rollouts:
    """Every step of a batch of generated episodes, in time order."""

    states: torch.Tensor  # (N, d) features
    actions: torch.Tensor  # (N,) long
    episode: np.ndarray  # (N,) which episode each step belongs to
    time: np.ndarray  # (N,) the step's index within its episode
    n_episodes: int


def roll_out(model: GAILModel, dynamics: Dynamics, n_episodes: int, rng: np.random.Generator) -> Rollouts:
    """The policy's own episodes, from ``dynamics.reset``; actions drawn from the policy
    with ``rng``, all episodes one vectorised step at a time."""
    world = dynamics.reset(n_episodes, rng)
    active = np.arange(n_episodes)
    states, actions, episodes, times = [], [], [], []
    for t in range(dynamics.horizon):
        if not len(active):
            break
        features = torch.from_numpy(dynamics.features(world[active]))
        with torch.no_grad():
            probs = F.softmax(model.policy(features), -1).double().numpy()
        # Inverse-CDF draws: the clip keeps a rounding shortfall of the last cumulative sum in range.
        chosen = np.minimum((probs.cumsum(-1) < rng.random((len(active), 1))).sum(-1), probs.shape[-1] - 1)
        states.append(features)
        actions.append(chosen)
        episodes.append(active)
        times.append(np.full(len(active), t))
        world[active], ended = dynamics.step(world[active], chosen, rng)
        active = active[~ended]
    return Rollouts(
        states=torch.cat(states),
        actions=torch.from_numpy(np.concatenate(actions)).long(),
        episode=np.concatenate(episodes),
        time=np.concatenate(times),
        n_episodes=n_episodes,
    )


def rewards_to_go(rewards: torch.Tensor, rollouts: Rollouts, discount: float) -> torch.Tensor:
    """G_t = sum_{k >= t} discount^(k - t) r_k within each episode, per step (N,)."""
    table = torch.zeros(rollouts.n_episodes, int(rollouts.time.max()) + 2, dtype=rewards.dtype)
    table[rollouts.episode, rollouts.time] = rewards
    for t in range(table.shape[1] - 2, -1, -1):
        table[:, t] += discount * table[:, t + 1]
    return table[rollouts.episode, rollouts.time]


def expert_steps(batch: UnitBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """The batch's real steps: their current states (n, d) and the expert's actions (n,)."""
    mask = batch.step_mask
    return batch.windows[..., -1, :][mask], batch.actions[mask]


def logistic_loss(logits: torch.Tensor, label: float) -> torch.Tensor:
    """The mean logistic loss of logits (N,) that should say ``label`` (1 or 0)."""
    return F.binary_cross_entropy_with_logits(logits, torch.full_like(logits, label))


@dataclass(frozen=True)
class AdversarialStep:
    """What a site's adversarial local epochs run over, and the loss of one step."""

    model: GAILModel
    expert: SegmentSet  # the segments D takes as the expert's: GAIL all training ones, ACIL the positive ones
    negative_states: torch.Tensor | None  # (n, d) every step of the negative trajectories; None for GAIL
    negative_actions: torch.Tensor | None  # (n,)
    dynamics: Dynamics
    config: ModelConfig
    rng: np.random.Generator

    @classmethod
    def of(
        cls,
        model: GAILModel,
        train_trajectories: list[Trajectory],
        train_segments: SegmentSet,
        dynamics: Dynamics,
        config: ModelConfig,
        segment_length: int,
        rng: np.random.Generator,
    ) -> AdversarialStep:
        if not isinstance(model, ACILModel):
            return cls(model, train_segments, None, None, dynamics, config, rng)
        positive = [t for t in train_trajectories if t.outcome == SURVIVED]
        negative = [t for t in train_trajectories if t.outcome == DIED]
        if not positive or not negative:
            raise ValueError(
                f"ACIL needs positive and negative training trajectories; this site has {len(positive)} and "
                f"{len(negative)}"
            )
        return cls(
            model,
            segment_trajectories(positive, segment_length),
            torch.from_numpy(np.concatenate([t.states for t in negative])),
            torch.from_numpy(np.concatenate([t.actions for t in negative])),
            dynamics,
            config,
            rng,
        )

    def loss(self, batch: UnitBatch) -> torch.Tensor:
        """The discriminators' losses and the policy-gradient loss of one step on ``batch``."""
        model = self.model
        rollouts = roll_out(model, self.dynamics, self.config.rollouts, self.rng)
        states, actions = expert_steps(batch)
        loss = logistic_loss(model.logit(model.discriminator, states, actions), 1.0) + generated_loss(model, rollouts)
        if isinstance(model, ACILModel):
            assert self.negative_states is not None and self.negative_actions is not None
            drawn = torch.from_numpy(self.rng.integers(len(self.negative_states), size=len(states)))
            negative = model.logit(
                model.cooperative_discriminator, self.negative_states[drawn], self.negative_actions[drawn]
            )
            loss = loss + logistic_loss(negative, 0.0)
        return loss + policy_loss(model, rollouts, self.config.discount)


def generated_loss(model: GAILModel, rollouts: Rollouts) -> torch.Tensor:
    """The discriminators' terms on the generated steps: they read no site data."""
    loss = logistic_loss(model.logit(model.discriminator, rollouts.states, rollouts.actions), 0.0)
    if isinstance(model, ACILModel):
        loss = loss + logistic_loss(
            model.logit(model.cooperative_discriminator, rollouts.states, rollouts.actions), 1.0
        )
    return loss


def policy_loss(model: GAILModel, rollouts: Rollouts, discount: float) -> torch.Tensor:
    """REINFORCE on the generated episodes, with the discriminators' reward (module docstring)."""
    with torch.no_grad():
        # -log(1 - sigmoid(x)) = softplus(x)
        reward = F.softplus(model.logit(model.discriminator, rollouts.states, rollouts.actions))
        if isinstance(model, ACILModel):
            # log sigmoid(x) = -softplus(-x)
            reward -= F.softplus(-model.logit(model.cooperative_discriminator, rollouts.states, rollouts.actions))
    returns = rewards_to_go(reward, rollouts, discount)
    advantage = (returns - returns.mean()) / (returns.std() + 1e-8) if len(returns) > 1 else returns * 0
    log_probs = F.log_softmax(model.policy(rollouts.states), -1)
    picked = log_probs.gather(-1, rollouts.actions[:, None]).squeeze(-1)
    return -(picked * advantage).mean()


def discriminator_inputs(model: GAILModel, batch: UnitBatch) -> torch.Tensor:
    """D's input at every step slot of a batch (R, S, m, d + A): the step's current state and
    its action's one-hot (padding slots too; the per-unit loss masks them)."""
    return model.discriminator_input(batch.windows[..., -1, :], batch.actions)


def discriminator_unit_losses(logits: torch.Tensor, batch: UnitBatch) -> torch.Tensor:
    """DP-SGD's per-unit term (U,): the mean over each unit's real steps of a logistic loss,
    from ``model.discriminators()``'s logits at every step slot (R, S, m, n). GAIL (n = 1):
    D's for the label "expert". ACIL (n = 2): that of D for a positive unit's steps, and
    that of C for the label "not the policy's" for a negative unit's."""
    per_step = F.softplus(-logits[..., 0])  # -log sigmoid(x) = softplus(-x)
    if logits.shape[-1] == 2:
        assert batch.negative is not None, "ACIL's batches say which slots hold negative segments"
        negative = batch.negative[..., None].expand_as(per_step)
        per_step = torch.where(negative, F.softplus(logits[..., 1]), per_step)  # -log(1 - sigmoid(x))
    mask = batch.step_mask.to(logits.dtype)
    per_row = (per_step * mask).flatten(1).sum(1)
    return batch.per_unit(per_row) / batch.per_unit(mask.flatten(1).sum(1))
