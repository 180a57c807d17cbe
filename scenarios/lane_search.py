"""highway-env's two lane searches with the same answers for a fraction of the work.

Every simulation step, every vehicle asks the road network for its closest lane (a weighted
distance to each lane of the network) and every IDM car asks the road for its leader and
follower (each other road user's coordinates on its lane and the lanes joined to it). On the
left turn's 20-lane intersection the two take over half of a step's time, and nearly all of it
goes to lanes and road users far from the one asking.

Both searches here skip only what provably cannot change their answer, so every trajectory is
the one highway-env computes, bit for bit:

- a lane's weighted distance to a point (``AbstractLane.distance_with_heading``: lateral offset,
  plus how far the point lies before or past the lane, plus the heading difference) is never
  less than the point's Euclidean distance to the lane's centre line, hence never less than its
  distance to a box holding that line. Lanes are visited nearest box first, and the search stops
  at the first box farther than the best distance found;
- a road user is on a lane (``AbstractLane.on_lane``, as the leader search asks it) only
  inside a box around the lane widened by the lane's half width, the search's one-metre margin
  and a vehicle length. Road users outside the boxes of every lane a search reads are left out
  of it before highway-env's own search runs.

Only highway-env's straight and circular lanes are boxed (their geometry is known exactly);
any other lane is always searched.
"""

from __future__ import annotations

import math

from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork

SLACK = 1e-6
"""Metres added to every box: far above the rounding of the distances it bounds."""


def centre_line_box(lane) -> tuple[float, float, float, float] | None:
    """``(x_min, y_min, x_max, y_max)`` holding the lane's centre line, or None if its kind is
    not known."""
    if type(lane) is StraightLane:
        (x0, y0), (x1, y1) = lane.start, lane.end
        return min(x0, x1), min(y0, y1), max(x0, x1), max(y0, y1)
    if type(lane) is CircularLane:
        return arc_box(lane)
    return None


def arc_box(lane: CircularLane) -> tuple[float, float, float, float]:
    """The box of a circular lane's arc: its two ends and every point of the circle where the
    arc reaches furthest along an axis (a multiple of 90 degrees within the swept phases)."""
    low, high = sorted((lane.start_phase, lane.end_phase))
    quarter = math.pi / 2
    phases = [low, high] + [
        k * quarter for k in range(math.ceil(low / quarter), math.floor(high / quarter) + 1)
    ]
    (cx, cy), radius = lane.center, lane.radius
    xs = [cx + radius * math.cos(phase) for phase in phases]
    ys = [cy + radius * math.sin(phase) for phase in phases]
    return min(xs), min(ys), max(xs), max(ys)


def box_distance(box: tuple[float, float, float, float], x: float, y: float) -> float:
    """Euclidean distance from ``(x, y)`` to the box (0 inside it)."""
    x_min, y_min, x_max, y_max = box
    dx = max(x_min - x, 0.0, x - x_max)
    dy = max(y_min - y, 0.0, y - y_max)
    return math.sqrt(dx * dx + dy * dy)


def on_lane_box(lane, margin: float) -> tuple[float, float, float, float] | None:
    """A box holding every point that ``lane.on_lane(..., margin=margin)`` accepts: lateral
    offset up to half the width plus ``margin``, from a vehicle length before the lane's start to
    one past its end (or None if the lane's kind is not known)."""
    box = centre_line_box(lane)
    if box is None:
        return None
    # radially at most half the width and the margin off the line, then along it at most a
    # vehicle length past its ends (on an arc, at most that far along the circle)
    grow = lane.width / 2 + margin + AbstractLane.VEHICLE_LENGTH + SLACK
    return box[0] - grow, box[1] - grow, box[2] + grow, box[3] + grow


class LaneSearchNetwork(RoadNetwork):
    """A road network whose closest-lane search visits lanes nearest box first and stops where
    no farther lane can be closer. Its lanes must not change once it is searched."""

    @classmethod
    def of(cls, network: RoadNetwork) -> LaneSearchNetwork:
        """The same lanes (shared, not copied) in a network that searches them this way."""
        searched = cls()
        searched.graph = network.graph
        return searched

    def _lanes(self) -> list:
        lanes = getattr(self, "_boxed_lanes", None)
        if lanes is None:
            lanes = [
                ((start, end, index), lane, centre_line_box(lane))
                for start, ends in self.graph.items()
                for end, parallel in ends.items()
                for index, lane in enumerate(parallel)
            ]
            self._boxed_lanes = lanes
        return lanes

    def get_closest_lane_index(self, position, heading=None):
        lanes = self._lanes()
        x, y = float(position[0]), float(position[1])
        bounds = [0.0 if box is None else box_distance(box, x, y) for _, _, box in lanes]
        best, best_order = math.inf, len(lanes)
        for order in sorted(range(len(lanes)), key=bounds.__getitem__):
            if bounds[order] > best + SLACK:
                break
            distance = lanes[order][1].distance_with_heading(position, heading)
            # the first lane of the network's order among equals, as numpy's argmin returns
            if distance < best or (distance == best and order < best_order):
                best, best_order = distance, order
        return lanes[best_order][0]


class NeighbourSearchRoad(Road):
    """A road whose leader-and-follower search leaves out the road users that lie outside every
    lane it reads (the asked lane and, with ``neighbour_vehicles_connected_lanes``, every lane
    that leaves its end or enters its start); highway-env's search then runs on the rest."""

    MARGIN = 1.0
    """The lateral margin highway-env's leader search gives ``on_lane``."""

    def _search_boxes(self, lane_index) -> list | None:
        connected = bool(self.neighbour_vehicles_connected_lanes)  # set after the scene is built
        cache = self.__dict__.setdefault("_search_box_cache", {})
        key = (lane_index, connected)
        if key not in cache:
            start, end, _ = lane_index
            lanes = [self.network.get_lane(lane_index)]
            if connected:
                lanes += [lane for parallel in self.network.graph.get(end, {}).values()
                          for lane in parallel]  # fmt: skip
                lanes += [lane for ends in self.network.graph.values()
                          for lane in ends.get(start, [])]  # fmt: skip
            boxes = [on_lane_box(lane, self.MARGIN) for lane in lanes]
            cache[key] = None if any(box is None for box in boxes) else boxes
        return cache[key]

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        boxes = self._search_boxes(lane_index) if lane_index else None
        if boxes is None:
            return super().neighbour_vehicles(vehicle, lane_index)

        def inside(user) -> bool:
            x, y = user.position
            return any(b[0] <= x <= b[2] and b[1] <= y <= b[3] for b in boxes)

        vehicles, objects = self.vehicles, self.objects
        self.vehicles = [v for v in vehicles if v is vehicle or inside(v)]
        self.objects = [o for o in objects if inside(o)]
        try:
            return super().neighbour_vehicles(vehicle, lane_index)
        finally:
            self.vehicles, self.objects = vehicles, objects
