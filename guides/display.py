"""The window a person guides from: a driver's view of the scene, the policy's frame as an inset,
and a heads-up display in a side panel.

The driver's view is a second highway-env renderer (offscreen, drawn into this window): larger
and further-seeing than the policy's camera (overtaking: 40 m behind to 60 m ahead;
left turn: the whole intersection and its approaches), with the ego outlined and its route
marked. It draws on its own surfaces, so the policy's observation is the same with or without
the window. A coloured border says who drives (red: you, blue: the agent), and a banner
announces each hand-over.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pygame
from highway_env.envs.common.graphics import EnvViewer

from scenarios.left_turn import EGO_ROUTE

PANEL_WIDTH = 320
"""Width of the side panel (heads-up display, inset, keys) [px]."""
INSET_WIDTH = 240
"""The policy's frame is shown this wide [px] (overtaking's 80x45 at 3x)."""
MIN_HEIGHT = 440
"""The panel needs this much height [px]."""
BORDER = 6
"""Width of the border that says who drives [px]."""
BANNER_SECONDS = 1.5
"""How long the hand-over banner stays up [s]."""
YOU, AGENT = (230, 40, 40), (40, 110, 230)
"""Border colours: the person drives, the agent drives."""


@dataclass(frozen=True)
class ViewConfig:
    """What the driver's view of a scenario shows."""

    size: tuple[int, int]
    """Width and height of the view [px]."""
    scaling: float
    """Pixels per metre."""
    centering: tuple[float, float]
    """Where the focus point sits in the view, as fractions of width and height."""
    focus: tuple[float, float]
    """World point at ``centering`` [m]; overtaking follows the ego along x."""
    follow_x: bool
    """Whether the focus moves with the ego along the road."""


VIEWS = {
    # 960 px at 9.6 px/m: 40 m behind the ego to 60 m ahead, all three lanes (y = 0..8 m)
    "overtake": ViewConfig((960, 440), 9.6, (0.4, 0.5), (0.0, 4.0), True),
    # 640 px at 6.4 px/m: 100 m square over the intersection box and its four approaches
    "left_turn": ViewConfig((640, 640), 6.4, (0.5, 0.5), (0.0, 3.0), False),
}


class DriverView(EnvViewer):
    """highway-env's renderer, offscreen, at a person's scale; drawn into the guide window."""

    def __init__(self, base, view: ViewConfig) -> None:
        config = dict(base.config)
        config.update(
            offscreen_rendering=True,
            screen_width=view.size[0],
            screen_height=view.size[1],
            scaling=view.scaling,
            centering_position=list(view.centering),
        )
        super().__init__(base, config=config)
        self.view = view

    def window_position(self) -> np.ndarray:
        x, y = self.view.focus
        return np.array([self.env.vehicle.position[0] if self.view.follow_x else x, y])

    def render(self) -> pygame.Surface:
        self.display()
        self._mark_route()
        ego = self.env.vehicle
        corners = [self.sim_surface.vec2pix(p) for p in ego.polygon()[:4]]
        pygame.draw.polygon(self.sim_surface, (255, 230, 0), corners, 3)
        return self.sim_surface

    def _mark_route(self) -> None:
        surface, base = self.sim_surface, self.env
        points = route_points(base)
        if len(points) > 1:
            pixels = [surface.vec2pix(p) for p in points]
            pygame.draw.lines(surface, (60, 220, 90), False, pixels, 3)
            pygame.draw.circle(surface, (60, 220, 90), pixels[-1], 8)
        if base.SCENARIO == "overtake":  # the finish line: green in lane 3, red elsewhere
            end = base.traffic.ego_start_x + base.traffic.route_length
            for index in range(base.LANES):
                lane = base.road.network.get_lane(("0", "1", index))
                half = lane.width_at(end) / 2
                start, stop = lane.position(end, -half), lane.position(end, half)
                colour = (60, 220, 90) if index == base._lane_index(base.LANES) else (220, 60, 60)
                pygame.draw.line(surface, colour, surface.vec2pix(start), surface.vec2pix(stop), 4)


def route_points(base) -> list[tuple[float, float]]:
    """World points along what is left of the ego's route (overtaking: the destination lane)."""
    if base.SCENARIO == "overtake":
        end = base.traffic.ego_start_x + base.traffic.route_length
        lane = base.road.network.get_lane(("0", "1", base._lane_index(base.LANES)))
        x = min(base.vehicle.position[0], end)
        return [tuple(lane.position(x, 0.0)), tuple(lane.position(end, 0.0))]
    if base.SCENARIO == "left_turn":
        points = [tuple(base.vehicle.position)]
        left = base.route_length() - base._distance
        along = base._distance + base._start_progress
        for index in EGO_ROUTE:
            lane = base.road.network.get_lane(index)
            offset = base._route_offsets[index]
            for s in np.linspace(0.0, lane.length, max(int(lane.length / 2), 2)):
                if along <= offset + s <= along + left:
                    points.append(tuple(lane.position(s, 0.0)))
        exit_lane = base.road.network.get_lane(EGO_ROUTE[-1])
        return points + [tuple(exit_lane.position(base.traffic.destination, 0.0))]
    return []


def route_length(base) -> float:
    """Length of the ego's route [m]."""
    if callable(getattr(base, "route_length", None)):
        return float(base.route_length())
    return float(base.traffic.route_length)


@dataclass
class Status:
    """What the heads-up display shows."""

    kind: str
    """Which guide - keyboard or gamepad."""
    you_drive: bool
    """The person is in control this step."""
    demonstration: bool
    """No agent - the person drives the whole episode."""
    interventions: int
    """Takeovers so far in this episode."""
    episode: int
    """Dataset index of the episode."""
    kept: int = 0
    """Episodes kept in this session."""
    discarded: int = 0
    """Episodes discarded in this session."""
    realtime_factor: float = 1.0
    """Wall-clock speed."""
    state: str = "driving"
    """Window state, also in its title (ready, countdown, driving, paused, episode over, ...)."""


class GuideWindow:
    """The pygame window: driver's view on the left, panel on the right; opened on first use."""

    def __init__(self, kind: str, controls: list[str]) -> None:
        pygame.display.init()
        pygame.font.init()
        self.kind, self.controls = kind, controls
        self.screen: pygame.Surface | None = None
        self.view: DriverView | None = None
        self.fonts: dict[int, pygame.font.Font] = {}
        self.inset: pygame.Surface | None = None
        self.base = None
        self._driver: bool | None = None
        self._banner: tuple[str, tuple, float] | None = None
        self.caption = ""

    def open(self, base) -> None:
        """Size the window for the scenario of ``base`` (once per environment, and again if an
        environment's ``close()`` shut pygame down meanwhile)."""
        if self.base is base and pygame.display.get_surface() is not None:
            return
        pygame.display.init()
        pygame.font.init()
        self.fonts = {size: pygame.font.Font(None, size) for size in (22, 28, 40, 96)}
        view = VIEWS.get(base.SCENARIO, VIEWS["overtake"])
        width, height = view.size
        self.screen = pygame.display.set_mode((width + PANEL_WIDTH, max(height, MIN_HEIGHT)))
        self.view, self.base = DriverView(base, view), base
        self.caption = ""  # highway-env's viewer renamed the window "Highway-env"

    def show(self, env, status: Status, overlay: list[str] | None = None, inset=False) -> None:
        """Draw one frame; ``inset=True`` refreshes the policy's frame (once per decision)."""
        base = env.unwrapped
        self.open(base)
        if inset or self.inset is None:
            self.inset = _enlarged(base.camera_image())
        self.screen.fill((24, 24, 28))
        self.screen.blit(self.view.render(), (0, 0))
        self._cue(status)
        self._panel(base, status)
        if overlay:
            self._overlay(overlay)
        self._title(status)
        pygame.display.flip()

    def _cue(self, status: Status) -> None:
        you = status.you_drive or status.demonstration
        if self._driver is not None and you != self._driver and not status.demonstration:
            text = "YOU HAVE CONTROL" if you else "AGENT HAS CONTROL"
            self._banner = (text, YOU if you else AGENT, time.monotonic() + BANNER_SECONDS)
        self._driver = you
        width, height = self.view.view.size
        pygame.draw.rect(self.screen, YOU if you else AGENT, (0, 0, width, height), BORDER)
        if self._banner is not None and time.monotonic() < self._banner[2]:
            text, colour, _ = self._banner
            pygame.draw.rect(self.screen, colour, (0, 0, width, 44))
            label = self.fonts[40].render(text, True, (255, 255, 255))
            self.screen.blit(label, label.get_rect(center=(width // 2, 22)))

    def _panel(self, base, status: Status) -> None:
        x = self.view.view.size[0] + 12
        you = status.you_drive or status.demonstration
        who = "YOU DRIVE" + (" (demonstration)" if status.demonstration else "")
        pygame.draw.rect(self.screen, YOU if you else AGENT, (x - 4, 8, PANEL_WIDTH - 16, 34))
        self._text(who if you else "AGENT DRIVES", (x, 14), 28)
        duration, length = base.config["duration"], route_length(base)
        lines = [
            f"speed       {base.vehicle.speed * 3.6:5.1f} km/h",
            f"distance    {base._distance:5.0f} / {length:.0f} m",
            f"time left   {max(duration - base.time, 0.0):5.1f} s",
            f"interventions {status.interventions}",
            f"episode {status.episode}   kept {status.kept}   discarded {status.discarded}",
            f"{status.kind}, speed x{status.realtime_factor:g}",
        ]
        for row, line in enumerate(lines):
            self._text(line, (x, 52 + 22 * row), 22)
        top = 52 + 22 * len(lines) + 6
        size = f"{base.camera.width}x{base.camera.height}"
        self._text(f"policy's view ({size})", (x, top), 22, (170, 170, 170))
        self.screen.blit(self.inset, (x, top + 18))
        for row, line in enumerate(self.controls):
            self._text(line, (x, top + 18 + self.inset.get_height() + 8 + 19 * row), 22)

    def _overlay(self, lines: list[str]) -> None:
        width, height = self.view.view.size
        box = pygame.Surface((width, height), pygame.SRCALPHA)
        box.fill((0, 0, 0, 170))
        self.screen.blit(box, (0, 0))
        big = len(lines) == 1 and len(lines[0]) <= 3  # a countdown digit
        fonts = [self.fonts[96 if big else 40]] + [self.fonts[28]] * (len(lines) - 1)
        y = height // 2 - sum(f.get_height() for f in fonts) // 2
        for font, line in zip(fonts, lines, strict=True):
            label = font.render(line, True, (255, 255, 255))
            self.screen.blit(label, label.get_rect(midtop=(width // 2, y)))
            y += font.get_height() + 4

    def _text(self, text: str, at, size: int, colour=(235, 235, 235)) -> None:
        self.screen.blit(self.fonts[size].render(text, True, colour), at)

    def _title(self, status: Status) -> None:
        caption = f"pta-rlhg guide ({self.kind}): episode {status.episode} {status.state}"
        if caption != self.caption or pygame.display.get_caption()[0] != caption:
            pygame.display.set_caption(caption)
            self.caption = caption


def _enlarged(image: np.ndarray) -> pygame.Surface:
    """The policy's frame at ``INSET_WIDTH``: whole pixels repeated when the width divides."""
    height, width = image.shape[:2]
    if INSET_WIDTH % width == 0:
        scale = INSET_WIDTH // width
        return _surface(np.kron(image, np.ones((scale, scale, 1), np.uint8)))
    size = (INSET_WIDTH, round(height * INSET_WIDTH / width))
    return pygame.transform.scale(_surface(image), size)


def _surface(image: np.ndarray) -> pygame.Surface:
    """An (H, W, 3) uint8 RGB image as a pygame surface."""
    return pygame.surfarray.make_surface(np.ascontiguousarray(np.swapaxes(image, 0, 1)))
