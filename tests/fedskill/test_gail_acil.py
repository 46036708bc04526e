"""GAIL and ACIL (fedskill.gail_acil): the models, the rollouts, the rewards, learning,
secure aggregation of every network, GAIL and ACIL under DP, and the refusals. GAIL's small grid-world secure run
shares the bc/convbc tests' fixture (tests/fedskill/test_model.py)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from fedskill.config import LossConfig, ModelConfig, config_from_dict
from fedskill.data.gridworld import EPISODE_ROOMS, N_FREE_CELLS, FourRooms, GridworldDynamics
from fedskill.data.segments import segment_trajectories, shuffled_segment_batches, trajectory_batch
from fedskill.data.sepsis import ACTION_SPACES, LEVELS, N_LIVE, SepsisDynamics, shipped_mdp
from fedskill.data.types import DIED, SURVIVED, Trajectory
from fedskill.dp_client import unit_gradients
from fedskill.federation_builder import build_federation
from fedskill.gail_acil import (
    AdversarialStep,
    Rollouts,
    discriminator_inputs,
    discriminator_unit_losses,
    rewards_to_go,
    roll_out,
)
from fedskill.model import ACILModel, GAILModel, build_model
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train
from fedskill.weights import get_shared_vector, shared_parameters
from privacy.secagg import SecureAggregator

STATE_DIM, N_ACTIONS = 4, 4


def _model(kind: str) -> GAILModel:
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind=kind, hidden=16, activation="tanh"), 8, STATE_DIM, N_ACTIONS)
    assert isinstance(model, GAILModel)
    return model


def test_gail_is_bcs_policy_and_a_discriminator_of_the_same_mlp_and_acil_adds_a_cooperative_one():
    gail, acil, bc = _model("gail"), _model("acil"), build_model(ModelConfig(kind="bc", hidden=16), 8, 4, 4)
    assert [tuple(p.shape) for p in gail.policy.parameters()] == [tuple(p.shape) for p in bc.parameters()]
    mlp = [(16, 8), (16,), (16, 16), (16,), (1, 16), (1,)]  # the state and the action's one-hot in, one logit out
    assert [tuple(p.shape) for p in gail.discriminator.parameters()] == mlp
    assert [type(layer).__name__ for layer in gail.discriminator] == ["Linear", "Tanh", "Linear", "Tanh", "Linear"]
    assert isinstance(acil, ACILModel) and [tuple(p.shape) for p in acil.cooperative_discriminator.parameters()] == mlp
    # Every network is federated: the shared vector holds them all, and there are no prototypes.
    assert len(shared_parameters(acil)) == len(list(acil.parameters())) == 18 and acil.prototypes is None
    windows = torch.randn(5, 8, STATE_DIM)
    assert torch.equal(gail(windows).logits, gail.policy(windows[:, -1]))
    states, actions = torch.randn(5, STATE_DIM), torch.tensor([0, 1, 2, 3, 0])
    logit = gail.logit(gail.discriminator, states, actions)
    assert logit.shape == (5,) and not torch.equal(logit, gail.logit(gail.discriminator, states, (actions + 1) % 4))


def test_the_policy_learns_at_its_own_step_and_the_discriminators_at_federation_lr():
    model = _model("acil")
    policy, others = model.parameter_groups(0.01)
    assert policy["lr"] == ModelConfig().policy_lr and set(policy["params"]) == set(model.policy.parameters())
    assert others["lr"] == 0.01 and len(others["params"]) == 12


def test_gridworld_dynamics_start_like_the_expert_move_like_the_world_and_end_on_the_target():
    world = FourRooms()
    dynamics = GridworldDynamics(world)
    states = dynamics.reset(2000, np.random.default_rng(0))
    positions, targets = np.divmod(states, N_FREE_CELLS)
    rooms = {(world.room_of[p], world.room_of[t]) for p, t in zip(positions, targets)}
    assert rooms == set(EPISODE_ROOMS)  # both diagonal directions, never from or to a hallway
    assert np.array_equal(dynamics.features(states), world.features(positions, targets))
    actions = np.arange(len(states)) % 4
    following, ended = dynamics.step(states, actions, np.random.default_rng(1))
    assert np.array_equal(following // N_FREE_CELLS, world.next_cell[positions, actions])
    assert np.array_equal(following % N_FREE_CELLS, targets) and not ended.any()  # targets are rooms apart
    beside = world.next_cell[targets[0], 0]  # one step from the target: the move back reaches it
    back = [a for a in range(4) if world.next_cell[beside, a] == targets[0]][0]
    _, ended = dynamics.step(np.array([beside * N_FREE_CELLS + targets[0]]), np.array([back]), None)
    assert ended.all()


def test_rewards_to_go_discount_within_each_episode_only():
    # Episode 0 takes three steps, episode 1 one; steps in time order, as roll_out records them.
    rollouts = Rollouts(torch.zeros(4, 1), torch.zeros(4).long(), np.array([0, 1, 0, 0]), np.array([0, 0, 1, 2]), 2)
    returns = rewards_to_go(torch.tensor([1.0, 5.0, 2.0, 4.0]), rollouts, 0.5)
    assert torch.allclose(returns, torch.tensor([1 + 0.5 * 2 + 0.25 * 4, 5.0, 2 + 0.5 * 4, 4.0]))


def test_rollouts_start_from_the_worlds_initial_distribution_and_follow_the_policy():
    model = _model("gail")
    dynamics = GridworldDynamics()
    with torch.no_grad():  # a policy that always goes up
        model.policy[-1].weight.zero_()
        model.policy[-1].bias.copy_(torch.tensor([50.0, 0.0, 0.0, 0.0]))
    rollouts = roll_out(model, dynamics, 32, np.random.default_rng(3))
    first = rollouts.time == 0
    starts = dynamics.features(dynamics.reset(32, np.random.default_rng(3)))
    assert np.array_equal(rollouts.states[first].numpy(), starts)
    assert (rollouts.actions == 0).all() and np.bincount(rollouts.episode).max() == dynamics.horizon  # never arrives


def _trajectory(i: int, outcome: int, action: int) -> Trajectory:
    return Trajectory(i, np.full((3, STATE_DIM), i, np.float32), np.full(3, action), outcome=outcome)


def test_acils_expert_is_the_positive_trajectories_and_its_negatives_the_others():
    trajectories = [_trajectory(0, SURVIVED, 1), _trajectory(1, DIED, 2), _trajectory(2, SURVIVED, 1)]
    segments = segment_trajectories(trajectories, 2)
    config = ModelConfig(kind="acil")
    step = AdversarialStep.of(_model("acil"), trajectories, segments, GridworldDynamics(), config, 2, None)
    assert step.expert.n_trajectories == 2 and set(step.expert.actions[step.expert.step_mask]) == {1}
    assert step.negative_actions.tolist() == [2, 2, 2] and (step.negative_states == 1).all()
    gail = AdversarialStep.of(_model("gail"), trajectories, segments, GridworldDynamics(), config, 2, None)
    assert gail.expert is segments and gail.negative_states is None
    with pytest.raises(ValueError, match="needs positive and negative training trajectories; this site has 2 and 0"):
        AdversarialStep.of(_model("acil"), trajectories[::2], segments, GridworldDynamics(), config, 2, None)


@pytest.mark.usefixtures("one_thread")
def test_an_adversarial_step_trains_each_network_on_its_own_loss():
    """The discriminator's loss falls on a fixed batch; the policy gradient moves the
    policy towards actions the discriminator rewards (here: action 2 everywhere)."""
    model = _model("gail")
    trajectories = [Trajectory(i, np.full((6, 4), 1 / 12 * (i + 1), np.float32), np.full(6, 2)) for i in range(4)]
    segments = segment_trajectories(trajectories, 3)
    rng = np.random.default_rng(0)
    step = AdversarialStep.of(model, trajectories, segments, GridworldDynamics(), ModelConfig(rollouts=8), 3, rng)
    with torch.no_grad():  # a discriminator that says "expert" for action 2 alone, through its unit 0
        for layer, unit_input in zip(model.discriminator[::2], (STATE_DIM + 2, 0, 0)):
            layer.weight.zero_()
            layer.bias.zero_()
            layer.weight[0, unit_input] = 5.0
    assert model.logit(model.discriminator, torch.zeros(4, 4), torch.arange(4)).argmax() == 2
    policy_before = get_shared_vector(model.policy)
    states = torch.from_numpy(GridworldDynamics().features(GridworldDynamics().reset(64, np.random.default_rng(1))))
    before = torch.softmax(model.policy(states), -1)[:, 2].mean()
    optimizer = torch.optim.Adam([{"params": model.policy.parameters(), "lr": 0.01}])
    for _ in range(20):
        batch = next(shuffled_segment_batches(segments, 4, rng))
        optimizer.zero_grad()
        step.loss(batch).backward()
        optimizer.step()
    assert not np.array_equal(policy_before, get_shared_vector(model.policy))
    assert torch.softmax(model.policy(states), -1)[:, 2].mean() > before + 0.2


# --- refusals: one line, exit 2, nothing written --------------------------------------------


def _refused(result, run, message: str) -> None:
    assert (result.returncode, result.stdout) == (2, ""), result.stderr
    assert result.stderr == f"error: command line: {message}\n"
    assert not run.exists()


@pytest.mark.parametrize("kind", ["gail", "acil"])
def test_an_adversarial_kind_on_recorded_data_is_refused_for_want_of_dynamics(kind, run_cli, tmp_path):
    data = tmp_path / "site.csv"
    data.write_text("trajectory_id,step,action,x\n0,0,a,1.0\n0,1,b,2.0\n")
    run = tmp_path / "run"
    result = run_cli("train", "--data", data, "--model", kind, "--out", run, "--no-progress")
    _refused(
        result,
        run,
        f"--model {kind} with data.source files: {kind} plays its policy in the source's dynamics, and this "
        "source has none (recorded trajectories only); use --model bc or convbc with these data, or a simulated "
        "source (gridworld, sepsis)",
    )


def test_acil_on_the_gridworld_is_refused_for_want_of_negatives_as_in_the_paper(run_cli, tmp_path):
    run = tmp_path / "run"
    _refused(
        run_cli("train", "--model", "acil", "--out", run, "--no-progress"),
        run,
        "--model acil with data.source gridworld: acil also learns from negative trajectories (stays that "
        "ended in death), and this source has none, as in the paper; use --model gail with it",
    )


def test_a_config_file_naming_acil_on_the_gridworld_names_its_key(run_cli, tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("model: {kind: acil}\n")
    result = run_cli("train", "--config", path, "--out", tmp_path / "run", "--no-progress")
    assert result.returncode == 2 and result.stderr.startswith(f"error: {path}: 'model.kind' acil with data.source")


# --- GAIL and ACIL under DP: DP-SGD on the discriminators' terms that read the data -----------


@pytest.mark.usefixtures("one_thread")
def test_gails_per_trajectory_gradients_are_each_trajectorys_own():
    """What DP-SGD clips: each unit's gradient of D's expert term, from one batched pass,
    equals autograd on that trajectory alone; the policy reads no data, so it has none."""
    model = _model("gail")
    rng = np.random.default_rng(0)
    trajectories = [
        Trajectory(i, rng.random((n, STATE_DIM)).astype(np.float32), rng.integers(4, size=n))
        for i, n in enumerate((3, 9, 5, 1))
    ]
    segments = segment_trajectories(trajectories, 2)
    batch = trajectory_batch(segments, np.arange(4), 2)  # the 9-step trajectory continues in extra rows
    assert len(batch.continues) > 0
    grads, losses = unit_gradients(model, LossConfig(), batch)
    assert set(grads) == {name for name, _ in model.discriminator.named_parameters()}
    for unit in range(4):
        alone = trajectory_batch(segments, np.array([unit]), 8)
        logits = model.discriminator(discriminator_inputs(model, alone))
        loss = discriminator_unit_losses(logits, alone).sum()
        states, actions = torch.from_numpy(trajectories[unit].states), torch.from_numpy(trajectories[unit].actions)
        expected = torch.nn.functional.softplus(-model.logit(model.discriminator, states, actions)).mean()
        assert torch.allclose(loss, expected) and torch.allclose(losses[unit], expected)
        for (name, p), g in zip(
            model.discriminator.named_parameters(), torch.autograd.grad(loss, list(model.discriminator.parameters()))
        ):
            assert torch.allclose(grads[name][unit], g, atol=1e-6), (unit, name)


@pytest.mark.usefixtures("one_thread")
def test_acils_per_trajectory_gradients_train_d_on_positives_and_c_on_negatives():
    """ACIL's DP term: a positive unit's gradient is D's expert term alone (none on C), a
    negative unit's is C's "not the policy's" term alone (none on D), each equal to
    autograd on that trajectory alone; the policy reads no data."""
    model = _model("acil")
    assert isinstance(model, ACILModel)
    rng = np.random.default_rng(1)
    outcomes = (SURVIVED, DIED, SURVIVED, DIED)
    trajectories = [
        Trajectory(i, rng.random((n, STATE_DIM)).astype(np.float32), rng.integers(4, size=n), outcome=o)
        for i, (n, o) in enumerate(zip((3, 9, 5, 2), outcomes))
    ]
    segments = segment_trajectories(trajectories, 2)
    batch = trajectory_batch(segments, np.arange(4), 2)  # the 9-step negative one continues in extra rows
    assert len(batch.continues) > 0
    grads, losses = unit_gradients(model, LossConfig(), batch)
    networks = {"0": model.discriminator, "1": model.cooperative_discriminator}
    assert {name.split(".")[0] for name in grads} == set(networks)
    for unit, outcome in enumerate(outcomes):
        states, actions = torch.from_numpy(trajectories[unit].states), torch.from_numpy(trajectories[unit].actions)
        trained, idle = ("0", "1") if outcome == SURVIVED else ("1", "0")
        logit = model.logit(networks[trained], states, actions)
        expected = torch.nn.functional.softplus(-logit if outcome == SURVIVED else logit).mean()
        assert torch.allclose(losses[unit], expected)
        for (name, _), g in zip(
            networks[trained].named_parameters(),
            torch.autograd.grad(expected, list(networks[trained].parameters())),
        ):
            assert torch.allclose(grads[f"{trained}.{name}"][unit], g, atol=1e-6), (unit, name)
        assert all(not grads[f"{idle}.{name}"][unit].any() for name, _ in networks[idle].named_parameters())


# --- ACIL on sepsis: it learns, through secure aggregation -----------------------------------

SEPSIS = {
    "data": {"source": "sepsis", "segment_length": 4, "sepsis": {"n_trajectories": 900}},
    "model": {"kind": "acil"},
    "federation": {"clients": 3, "rounds": 8, "local_epochs": 2, "batch_size": 64},
}


@pytest.fixture(scope="module")
def acil_run(tmp_path_factory):
    uploads: list[np.ndarray] = []
    original = SecureAggregator.aggregate

    def spy(self, inputs, *, purpose):  # test-only: what each client put in
        uploads.extend(np.asarray(v, dtype=np.float64) for v in inputs.values())
        return original(self, inputs, purpose=purpose)

    config = config_from_dict(SEPSIS)
    run = prepare_run_dir(config, tmp_path_factory.mktemp("acil") / "run")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SecureAggregator, "aggregate", spy)
        metrics = train(config, run, progress=False)
    return SimpleNamespace(config=config, run=run, metrics=metrics, uploads=uploads)


@pytest.mark.slow
@pytest.mark.needs_mdp
def test_acil_on_sepsis_learns_beyond_the_majority_action(acil_run):
    federation = build_federation(acil_run.config)
    for client in federation.clients:
        majority = np.bincount(np.concatenate([t.actions for t in client.train_trajectories])).argmax()
        evaluated = federation.source.metadata.evaluated(client.test_trajectories)
        local = acil_run.metrics["clients"][str(client.id)]["local"]
        assert local["jaccard"] > np.mean(np.concatenate([t.actions for t in evaluated]) == majority) + 0.05
    assert acil_run.metrics["average"]["local"]["mi_auc"] > 0.65


@pytest.mark.slow
@pytest.mark.needs_mdp
def test_acils_three_networks_are_uploaded_masked_only(acil_run):
    federation = build_federation(acil_run.config)
    # Each upload: the three networks' weights times the site's FedAvg weight, then that weight.
    weights = {c.fedavg_weight for c in federation.clients}
    assert len(acil_run.uploads) == 3 * 8
    assert all(len(u) == len(federation.server.shared) + 1 and u[-1] in weights for u in acil_run.uploads)
    views = [json.loads(p.read_text()) for p in sorted((acil_run.run / "server_view").glob("*.json"))]
    assert len(views) == 8 and all("plaintext" not in v for v in views)
    sums = [np.asarray(v["decoded_sum"]) for v in views]
    for upload in acil_run.uploads:
        assert all(np.abs(s - upload).max() > 1e-3 for s in sums), "a decoded sum equals one client's upload"


@pytest.mark.needs_mdp
def test_sepsis_dynamics_start_from_d0_and_keep_the_policys_fluid_level():
    mdp = shipped_mdp()
    dynamics = SepsisDynamics(mdp, ACTION_SPACES["iv"], horizon=20)
    states = dynamics.reset(500, np.random.default_rng(0))
    assert (mdp.start[states] > 0).all() and np.array_equal(dynamics.features(states), mdp.centres[states])
    # The joint action drawn for fluid level a has fluid level a; the vasopressor level is the
    # clinicians' at that state and fluid level.
    sampler = dynamics.joint_sampler
    state = int(states[0])
    for level in range(LEVELS):
        row = state * LEVELS + level
        drawn = sampler.support[row][np.diff(np.concatenate([[0.0], sampler.cdf[row]])) > 0]
        assert set(drawn // LEVELS) == {level}
        clinicians = mdp.policy[state, level * LEVELS : (level + 1) * LEVELS]
        if clinicians.sum() > 0:
            assert set(drawn) == set(level * LEVELS + np.flatnonzero(clinicians))
    following, ended = dynamics.step(states, np.zeros(len(states), dtype=np.int64), np.random.default_rng(1))
    assert np.array_equal(ended, following >= N_LIVE) and (following < len(mdp.start)).all()
