"""The four-rooms grid-world of paper section 4.1: world, multi-modal expert and data generator.

The expert has a latent *style* per trajectory, because styles are the skills FedSkill is
meant to discover. A style combines the intermediate room the route goes through (NE or SW)
with the axis the expert prefers when two moves both shorten the path (vertical or
horizontal). The policy is Markov in (position, target, style), so the style is not readable
from the current state in the start room, yet it shows in the last few moves.

Everything here is plain numpy and fully determined by the seed: this is benchmark data, not
a secret, and the references in ``references.py`` compute exact quantities from the same
tables the generator samples from.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from fedskill.data.types import SourceMetadata, Trajectory

# Row 0 is at the top; "w" is a wall. The classic options layout (Sutton, Precup & Singh).
LAYOUT = (
    "wwwwwwwwwwwww",
    "w     w     w",
    "w     w     w",
    "w           w",
    "w     w     w",
    "w     w     w",
    "ww wwww     w",
    "w     www www",
    "w     w     w",
    "w     w     w",
    "w           w",
    "w     w     w",
    "wwwwwwwwwwwww",
)
SIZE = len(LAYOUT)
N_FREE_CELLS = 104

ACTIONS = ("up", "down", "left", "right")
N_ACTIONS = len(ACTIONS)
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])  # (d_row, d_col) per action
VERTICAL_ACTIONS = (0, 1)

# State features: agent row, agent col, target row, target col, each divided by SIZE - 1 so
# they lie in [0, 1]. Cell (0, 0) is a wall, so an all-zero row never is a real state and can
# serve as the model's padding.
STATE_DIM = 4
FEATURE_SCALE = float(SIZE - 1)

# Episodes run along the diagonal, in either direction with equal probability.
EPISODE_ROOMS = (("NW", "SE"), ("SE", "NW"))  # (start room, target room)
# Style = 2 * route + preference.
ROUTES = ("NE", "SW")  # the intermediate room the expert walks through
PREFERENCES = ("vertical", "horizontal")  # axis chosen when two moves both shorten the path
N_STYLES = len(ROUTES) * len(PREFERENCES)

DEFAULT_EXPLORATION = 0.05
# A trajectory that has not reached its target after MAX_STEPS actions is cut there. At the
# default exploration rate this never happens in practice (without exploration an episode
# takes 9 to 23 steps; P(still running after 200) < 1e-79), but the references in
# references.py account for the cap exactly anyway, so any exploration rate is supported.
MAX_STEPS = 200
DEFAULT_N_TRAJECTORIES = 14195  # the paper's Table 1

METADATA = SourceMetadata(
    feature_names=tuple(f"{whose} {axis} / {SIZE - 1}" for whose in ("agent", "target") for axis in ("row", "column")),
    action_names=ACTIONS,
    ordinal_actions=False,
    segment_length=8,  # the paper's m for the grid-world (section 4.1.1)
    evaluation_subset="all",  # no negative trajectories (paper section 4.3)
    segment_drawing="four_rooms",
)


def style_name(style: int) -> str:
    """Human-readable style, e.g. ``"NE-vertical"``."""
    return f"{ROUTES[style // 2]}-{PREFERENCES[style % 2]}"


class FourRooms:
    """The static world: free cells, rooms, hallways, moves and shortest-path distances.

    Cells are numbered 0..103 in row-major order of the free cells. Rooms and hallways are
    derived from ``LAYOUT`` rather than typed in, so the layout is the single source of truth.
    """

    def __init__(self) -> None:
        free = np.array([[ch != "w" for ch in row] for row in LAYOUT])
        self.cells = np.argwhere(free)  # (n, 2) row, col
        self.n_cells = len(self.cells)
        if self.n_cells != N_FREE_CELLS:
            raise AssertionError(f"layout has {self.n_cells} free cells, expected {N_FREE_CELLS}")
        self.index = np.full((SIZE, SIZE), -1)
        self.index[free] = np.arange(self.n_cells)

        # Moving into a wall leaves the agent in place (the outer wall makes this in-bounds).
        destinations = self.cells[:, None, :] + MOVES[None, :, :]
        moved = self.index[destinations[..., 0], destinations[..., 1]]
        self.next_cell = np.where(moved >= 0, moved, np.arange(self.n_cells)[:, None])  # (n, 4)

        self.hallway_cells = [c for c in range(self.n_cells) if self._is_hallway(c)]
        self.room_cells = self._find_rooms(set(self.hallway_cells))
        room_of = {c: name for name, cells in self.room_cells.items() for c in cells}
        self.room_of: tuple[str | None, ...] = tuple(room_of.get(c) for c in range(self.n_cells))
        # Each hallway joins exactly two rooms; key it by that pair.
        self.hallways: dict[frozenset[str], int] = {}
        for c in self.hallway_cells:
            neighbours = {self.room_of[n] for n in self.next_cell[c] if n != c}
            self.hallways[frozenset(neighbours)] = c
        self.distance = np.stack([self._bfs(c) for c in range(self.n_cells)])  # (n, n)

    def _is_hallway(self, cell: int) -> bool:
        """A gap in an inner wall: walls on both sides along one axis, open along the other."""
        up, down, left, right = (n == cell for n in self.next_cell[cell])  # True: wall there
        return (up and down and not (left or right)) or (left and right and not (up or down))

    def _find_rooms(self, hallways: set[int]) -> dict[str, np.ndarray]:
        """Connected components of the free cells once hallways are removed, named by quadrant."""
        rooms: dict[str, np.ndarray] = {}
        unseen = set(range(self.n_cells)) - hallways
        while unseen:
            component, frontier = set(), [unseen.pop()]
            while frontier:
                cell = frontier.pop()
                component.add(cell)
                for n in self.next_cell[cell]:
                    if n in unseen:
                        unseen.remove(n)
                        frontier.append(n)
            cells = np.array(sorted(component))
            row, col = self.cells[cells].mean(axis=0)
            name = ("N" if row < SIZE / 2 else "S") + ("W" if col < SIZE / 2 else "E")
            rooms[name] = cells
        if sorted(rooms) != ["NE", "NW", "SE", "SW"]:
            raise AssertionError(f"expected four rooms, found {sorted(rooms)}")
        return rooms

    def _bfs(self, source: int) -> np.ndarray:
        """Shortest-path lengths (in moves) from ``source`` to every cell."""
        dist = np.full(self.n_cells, -1)
        dist[source] = 0
        queue = deque([source])
        while queue:
            cell = queue.popleft()
            for n in self.next_cell[cell]:
                if dist[n] < 0:
                    dist[n] = dist[cell] + 1
                    queue.append(n)
        return dist

    def features(self, positions: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """State features (..., 4) float32 for agent and target cell indices of equal shape."""
        coords = np.concatenate([self.cells[positions], self.cells[targets]], axis=-1)
        return (coords / FEATURE_SCALE).astype(np.float32)

    def decode(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Agent and target cell indices of real states (..., 4); raises on anything else."""
        scaled = np.asarray(states, dtype=np.float64) * FEATURE_SCALE
        coords = np.rint(scaled).astype(int)
        if (
            scaled.shape[-1] != STATE_DIM
            or not np.allclose(scaled, coords, atol=1e-3)
            or coords.min(initial=0) < 0
            or coords.max(initial=0) >= SIZE
        ):
            raise ValueError("not grid-world states: features must be cell coordinates / 12")
        positions = self.index[coords[..., 0], coords[..., 1]]
        targets = self.index[coords[..., 2], coords[..., 3]]
        if (positions < 0).any() or (targets < 0).any():
            raise ValueError("not grid-world states: a coordinate is a wall (padding?)")
        return positions, targets


class Expert:
    """The multi-modal expert: pi(a | s, style) = (1 - eps) * onehot(expert action) + eps / 4.

    By the room the agent is in, it heads for the next waypoint of its route: from the start
    room to the hallway into the intermediate room, from there (and inside the intermediate
    room) to the hallway into the target room, from there (and inside the target room) to the
    target. Anywhere else, which only exploration can reach (the other intermediate room and
    its hallways), it heads straight for the target. It always moves along a shortest path to
    the current waypoint; when two moves both shorten it, the style's preferred axis decides,
    and among moves on the same axis the lower action index wins.

    Targets are only ever cells of the NW and SE rooms; all tables are indexed by a *target
    slot* 0..44 into ``targets``. The entries at position == target are never used, because
    an episode ends on reaching the target.
    """

    def __init__(self, exploration: float = DEFAULT_EXPLORATION, world: FourRooms | None = None):
        if not 0.0 <= exploration <= 1.0:
            raise ValueError(f"exploration must be in [0, 1], got {exploration}")
        self.exploration = exploration
        self.world = world if world is not None else FourRooms()
        w = self.world
        self.targets = np.concatenate([w.room_cells[target] for _, target in EPISODE_ROOMS])
        self.target_slot = np.full(w.n_cells, -1)
        self.target_slot[self.targets] = np.arange(len(self.targets))

        waypoints = np.array(
            [
                [[self._waypoint(pos, target, style) for pos in range(w.n_cells)] for target in self.targets]
                for style in range(N_STYLES)
            ]
        )  # (styles, target slots, cells)
        self.action = self._shortest_path_actions(waypoints)
        onehot = np.eye(N_ACTIONS)[self.action]
        self.policy = (1.0 - exploration) * onehot + exploration / N_ACTIONS  # (g, t, n, 4)
        # P(s' | s) sums over actions: e.g. two moves into walls both leave the agent in place.
        moves = np.eye(w.n_cells)[w.next_cell]  # (n, 4, n)
        self.transition = np.einsum("gtsa,san->gtsn", self.policy, moves)  # (g, t, n, n)

        # Given the target, the start is uniform over the opposite room (never a hallway).
        self.start_probs = np.zeros((len(self.targets), w.n_cells))
        for slot, target in enumerate(self.targets):
            start_room = self._start_room(target)
            self.start_probs[slot, w.room_cells[start_room]] = 1.0 / len(w.room_cells[start_room])

    def _start_room(self, target: int) -> str:
        return next(start for start, room in EPISODE_ROOMS if room == self.world.room_of[target])

    def _waypoint(self, pos: int, target: int, style: int) -> int:
        """The cell the expert is currently heading for (see the class docstring)."""
        w = self.world
        start_room, target_room = self._start_room(target), w.room_of[target]
        assert target_room is not None, "targets lie inside rooms, never in a hallway"
        via = ROUTES[style // 2]
        into_via = w.hallways[frozenset((start_room, via))]
        into_target = w.hallways[frozenset((via, target_room))]
        if w.room_of[pos] == start_room:
            return into_via
        if pos == into_via or w.room_of[pos] == via:
            return into_target
        return target

    def _shortest_path_actions(self, waypoints: np.ndarray) -> np.ndarray:
        """Per (style, target, position): a move that shortens the path, preferred axis first."""
        w = self.world
        here = w.distance[waypoints, np.arange(w.n_cells)]  # (g, t, n)
        after = w.distance[waypoints[..., None], w.next_cell]  # (g, t, n, 4)
        closer = after == here[..., None] - 1
        at_target = np.arange(w.n_cells)[None, None, :] == self.targets[None, :, None]
        if not (closer.any(axis=-1) | at_target).all():
            raise AssertionError("some non-target cell has no move towards its waypoint")
        vertical = np.isin(np.arange(N_ACTIONS), VERTICAL_ACTIONS)
        prefers_vertical = (np.arange(N_STYLES) % 2 == 0)[:, None, None, None]
        on_preferred_axis = vertical == prefers_vertical  # (g, 1, 1, 4)
        # argmax returns the first maximum: preferred closer moves (2), then other closer (1).
        return np.argmax(closer * (1 + on_preferred_axis), axis=-1)

    def locate(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position cell, target slot) of real states (..., 4); raises on non-episode targets."""
        positions, targets = self.world.decode(states)
        slots = self.target_slot[targets]
        if (slots < 0).any():
            raise ValueError("a target outside the NW and SE rooms is not an episode target")
        return positions, slots


def episode_starts(world: FourRooms, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n episodes' (start cell, target cell): a diagonal direction at random, then a start
    uniform in its start room and a target uniform in its target room."""
    direction = rng.integers(len(EPISODE_ROOMS), size=n)
    starts, targets = np.empty(n, dtype=int), np.empty(n, dtype=int)
    for d, (start_room, target_room) in enumerate(EPISODE_ROOMS):
        chosen = direction == d
        starts[chosen] = rng.choice(world.room_cells[start_room], size=chosen.sum())
        targets[chosen] = rng.choice(world.room_cells[target_room], size=chosen.sum())
    return starts, targets


class GridworldDynamics:
    """The four-rooms world as ``fedskill.data.types.Dynamics``: episodes start as the
    expert's do (``episode_starts``) and end on the target or after MAX_STEPS actions.
    A world state is ``position * N_FREE_CELLS + target``."""

    horizon = MAX_STEPS

    def __init__(self, world: FourRooms | None = None) -> None:
        self.world = world if world is not None else FourRooms()

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        starts, targets = episode_starts(self.world, n, rng)
        return starts * N_FREE_CELLS + targets

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        positions, targets = np.divmod(states, N_FREE_CELLS)
        moved = self.world.next_cell[positions, actions]  # deterministic moves: rng is not read
        return moved * N_FREE_CELLS + targets, moved == targets

    def features(self, states: np.ndarray) -> np.ndarray:
        positions, targets = np.divmod(states, N_FREE_CELLS)
        return self.world.features(positions, targets)


def generate_gridworld(
    n_trajectories: int = DEFAULT_N_TRAJECTORIES,
    seed: int = 0,
    exploration: float = DEFAULT_EXPLORATION,
) -> list[Trajectory]:
    """Sample expert demonstrations, deterministic from ``seed``; ids are 0..n-1.

    All trajectories are simulated together, one vectorised step at a time, so the default
    14,195 take well under a second.
    """
    if n_trajectories < 0:
        raise ValueError(f"n_trajectories must be >= 0, got {n_trajectories}")
    expert = Expert(exploration)
    world = expert.world
    rng = np.random.default_rng(seed)
    n = n_trajectories

    starts, targets = episode_starts(world, n, rng)
    styles = rng.integers(N_STYLES, size=n)
    slots = expert.target_slot[targets]

    positions = np.full((n, MAX_STEPS), -1)
    actions = np.full((n, MAX_STEPS), -1)
    lengths = np.zeros(n, dtype=int)
    current = starts.copy()
    active = np.arange(n)
    for t in range(MAX_STEPS):
        if len(active) == 0:
            break
        here = current[active]
        explore = rng.random(len(active)) < exploration
        chosen = np.where(
            explore,
            rng.integers(N_ACTIONS, size=len(active)),
            expert.action[styles[active], slots[active], here],
        )
        positions[active, t], actions[active, t] = here, chosen
        lengths[active] = t + 1
        current[active] = world.next_cell[here, chosen]
        active = active[current[active] != targets[active]]

    return [
        Trajectory(
            id=i,
            states=world.features(positions[i, : lengths[i]], np.full(lengths[i], targets[i])),
            actions=actions[i, : lengths[i]].astype(np.int64),
            style=int(styles[i]),
        )
        for i in range(n)
    ]
