"""The window a person guides from: the camera enlarged, and a heads-up display."""

from __future__ import annotations

import numpy as np
import pygame


def input_events():
    """The pending pygame events; closing the window stops the recording like Ctrl-C."""
    for event in pygame.event.get():
        if event.type == pygame.QUIT:
            raise KeyboardInterrupt("the guide window was closed")
        yield event


class GuideWindow:
    SCALE = 8

    def __init__(self, title: str) -> None:
        pygame.display.init()
        pygame.font.init()
        self.screen = pygame.display.set_mode((80 * self.SCALE, 45 * self.SCALE))
        pygame.display.set_caption(f"pta-rlhg guide ({title})")
        self.font = pygame.font.Font(None, 28)

    def show(self, env, in_control: bool, interventions: int) -> None:
        base = env.unwrapped
        image = np.kron(base.camera_image(), np.ones((self.SCALE, self.SCALE, 1), np.uint8))
        surface = pygame.surfarray.make_surface(np.ascontiguousarray(np.swapaxes(image, 0, 1)))
        self.screen.blit(surface, (0, 0))
        info = base._info(None)
        lines = [
            "YOU DRIVE" if in_control else "agent drives",
            f"speed {info['speed']:.1f} m/s   distance {info['distance']:.0f} m",
            f"interventions {interventions}",
        ]
        for row, text in enumerate(lines):
            color = (255, 80, 80) if row == 0 and in_control else (255, 255, 255)
            self.screen.blit(self.font.render(text, True, color), (10, 10 + 26 * row))
        pygame.display.flip()
