"""A human-like ObjectNav demonstrator, modelled on how Habitat-Web's teleoperators behave.

Behaviour, in order of priority:
1. **Target in sight** — once enough pixels of the target (any instance of the category; the one
   instance for InsINav) are visible within 5 m, walk to the nearest view point of that instance,
   turn to face it, and STOP (within 1 m of it, as the task asks).
2. **Look around** at the start: a full turn on the spot (sometimes half), like most humans do.
3. **Explore room by room**: walk into the current room far enough to see it, then head for a door
   to a room not yet visited — preferring the nearest one, with some randomness — and through it;
   when every neighbouring room has been visited, backtrack to the closest unvisited room. So the
   waypoint a human reaches 11 steps later usually lies through a doorway or along free space.
4. **Imperfect**: occasional random turns, and now and then a glance (two turns one way, two back)
   on entering a room.

It perceives the target through the simulator's semantic map (privileged semantics) and knows
the floor plan's doors (a human sees doorways); it never uses the target's position before the
target is in sight.
"""

from __future__ import annotations

import math

import numpy as np

from imaginenav_data.poses import wrap_angle
from imaginenav_data.schema import STOP, TURN_LEFT, TURN_RIGHT
from imaginenav_eval.sim.episodes import objects_distance_field
from imaginenav_eval.sim.shortest_path import ShortestPathFollower


class HumanLikeDemonstrator:
    name = "human-like"

    def __init__(self, min_target_pixels: float = 0.004, sight_range: float = 5.0, random_turn_p: float = 0.03,
                 glance_p: float = 0.35, **_):
        self.min_target_pixels = min_target_pixels
        self.sight_range = sight_range
        self.random_turn_p = random_turn_p
        self.glance_p = glance_p

    # ------------------------------------------------------------------ perception
    def _visible_instance(self, env, obs, episode):
        inst = obs["instance"]
        depth = obs["depth"]
        ids = [episode.goal_object_id] if episode.task == "insinav" else episode.goal_object_ids
        near = depth < self.sight_range
        best, best_n = None, 0
        need = self.min_target_pixels * inst.size
        for i in ids:
            n = int(np.count_nonzero((inst == i) & near))
            if n >= need and n > best_n:
                # only an instance the agent can actually walk up to
                f = objects_distance_field(env.house, [i])
                if math.isfinite(env.house.navgrid.lookup(f, env.pose[0], env.pose[1])):
                    best, best_n = i, n
        return best

    # ------------------------------------------------------------------ helpers
    def _door_entries(self, house):
        """For each door: {room index: a navigable point 0.7 m inside that room}."""
        grid = house.navgrid
        out = []
        for d in house.doors:
            cx, cy = d.center
            ent = {}
            for side, room in ((-1, d.rooms[0]), (1, d.rooms[1])):
                # which side of the wall line is this room on?
                rx, ry = house.rooms[room].center
                s = np.sign((rx - cx) if d.vertical else (ry - cy)) or side
                px, py = (cx + s * 0.7, cy) if d.vertical else (cx, cy + s * 0.7)
                r, c = grid.to_cell(px, py)
                rr, cc = grid.nearest_navigable(int(r), int(c), max_radius=10)
                if rr is not None and grid.main_region()[rr, cc]:
                    ent[room] = tuple(float(v) for v in grid.cell_center(rr, cc))
            if len(ent) == 2:
                out.append((d, ent))
        return out

    def _room_view_point(self, house, room):
        grid = house.navgrid
        cx, cy = house.rooms[room].center
        r, c = grid.to_cell(cx, cy)
        rr, cc = grid.nearest_navigable(int(r), int(c), max_radius=40)
        if rr is None or not grid.main_region()[rr, cc]:
            return None
        return tuple(float(v) for v in grid.cell_center(rr, cc))

    # ------------------------------------------------------------------ episode
    def run(self, env, episode, rng) -> dict:
        obs = env.reset(episode)
        house = env.house
        frames, labels = [obs], []
        entries = self._door_entries(house)
        visited = set()
        plan: list = []  # queue of ("turn", n, dir) / ("goto", (x, y), tag) / ("face", target_id) / ("stop",)
        target = None
        # 2. look around at the start
        n_look = 12 if rng.random() < 0.7 else 6
        plan.append(("turn", n_look, TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT))
        done = False
        info = {}
        idle = 0
        while not done:
            room = house.room_at(env.pose[0], env.pose[1])
            if room is not None:
                visited.add(room)
            # 1. target in sight?
            if target is None:
                seen = self._visible_instance(env, obs, episode)
                if seen is not None:
                    target = seen
                    plan = [("approach", seen), ("face", seen), ("stop",)]
            if not plan:
                plan = self._next_exploration(env, rng, entries, visited, room)
            action = self._act(env, plan)
            if action is None:
                idle += 1
                if idle < 50:
                    continue
                action, plan = TURN_LEFT, []
            idle = 0
            if action != STOP and target is None and rng.random() < self.random_turn_p:
                action = TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT
            labels.append(action)
            obs, _, done, info = env.step(action)
            if not done:
                frames.append(obs)
        return {"frames": frames, "labels": labels, "executed": labels, "metrics": info["metrics"],
                "target_seen": target is not None, "rooms_visited": len(visited)}

    def _next_exploration(self, env, rng, entries, visited, room):
        house = env.house
        x, y = env.pose[0], env.pose[1]
        grid = house.navgrid
        options = []
        for d, ent in entries:
            if room in ent:
                other = next(r for r in ent if r != room)
                if other not in visited:
                    ex, ey = ent[room]
                    dist = grid.geodesic_distance((x, y), (ex, ey))
                    options.append((dist, other, ent))
        if not options:
            # backtrack: the closest entry of any unvisited room
            for d, ent in entries:
                for r_in, pt in ent.items():
                    if r_in not in visited:
                        dist = grid.geodesic_distance((x, y), pt)
                        if math.isfinite(dist):
                            options.append((dist, r_in, ent))
            if not options:
                visited.clear()  # seen everything and no target: start over
                r = int(rng.integers(len(house.rooms)))
                vp = self._room_view_point(house, r)
                return [("goto", vp)] if vp else [("turn", 12, TURN_LEFT)]
        dists = np.asarray([o[0] for o in options])
        w = np.exp(-(dists - dists.min()) / 1.5)
        k = int(rng.choice(len(options), p=w / w.sum()))
        _, nxt, ent = options[k]
        steps = []
        if room in ent:
            steps.append(("goto", ent[room]))
        steps.append(("goto", ent[nxt]))
        if rng.random() < self.glance_p:
            d = TURN_LEFT if rng.random() < 0.5 else TURN_RIGHT
            back = TURN_RIGHT if d == TURN_LEFT else TURN_LEFT
            steps += [("turn", 2, d), ("turn", 2, back)]
        vp = self._room_view_point(house, nxt)
        if vp is not None:
            steps.append(("goto", vp))
        return steps

    def _follow(self, env, plan, field, stop_distance):
        """One shortest-path action towards ``field``'s goal; pops the plan step on arrival."""
        a = ShortestPathFollower(env.house.navgrid, field, stop_distance=stop_distance).next_action(env.pose)
        if a == STOP:
            plan.pop(0)
            return None
        return a

    def _act(self, env, plan):
        step = plan[0]
        kind = step[0]
        x, y, yaw = env.pose
        if kind == "turn":
            n, d = step[1], step[2]
            if n <= 1:
                plan.pop(0)
            else:
                plan[0] = ("turn", n - 1, d)
            return d
        if kind == "goto":
            gx, gy = step[1]
            if math.hypot(gx - x, gy - y) < 0.3:
                plan.pop(0)
                return None
            return self._follow(env, plan, env.house.navgrid.point_field(gx, gy), 0.25)
        if kind == "approach":
            return self._follow(env, plan, objects_distance_field(env.house, [step[1]]), 0.0)
        if kind == "face":
            obj = env.house.object(step[1])
            cx, cy = obj.center
            err = wrap_angle(math.atan2(cy - y, cx - x) - yaw)
            if abs(err) <= math.radians(16):
                plan.pop(0)
                return None
            return TURN_LEFT if err > 0 else TURN_RIGHT
        if kind == "stop":
            plan.pop(0)
            return STOP
        raise AssertionError(kind)
