"""Recording CarRacing episodes into an episode store: the scripted expert and keyboard teleop.

Both go through `record_episode`, so a human's demonstrations and the expert's have the same
format (RGB frames, (steer, gas, brake), per-step reward and track seed) and train the same way.

Teleoperation (as the paper's demonstrations were recorded): arrow keys steer, accelerate and
brake; Backspace discards the episode in progress; Esc or closing the window stops. With
`SDL_VIDEODRIVER=dummy` it runs without a display (the tests drive it with scripted key events).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path

import gymnasium as gym
import numpy as np

from d2bc.data.store import EpisodeStore, EpisodeWriter, StoreSpec
from d2bc.envs.carracing.env import (
    ACTION_HIGH,
    ACTION_LOW,
    ACTION_NAMES,
    ENV_ID,
    SUCCESS_SCORE,
    make_carracing,
)
from d2bc.envs.carracing.expert import CarRacingExpert
from d2bc.errors import D2BCError
from d2bc.progress import tqdm


class StopRecording(Exception):
    """Raised by an action source to end the recording session (Esc, window closed)."""


class DiscardEpisode(Exception):
    """Raised by an action source to throw away the episode in progress."""


def carracing_spec() -> StoreSpec:
    return StoreSpec(
        env_id=ENV_ID,
        obs_shape=(96, 96, 3),
        action_names=ACTION_NAMES,
        action_low=ACTION_LOW,
        action_high=ACTION_HIGH,
        extras={"reward": (), "track_seed": ()},
        control_hz=50.0,
    )


def open_store(path: Path, metadata: dict) -> EpisodeStore:
    if path.exists():
        store = EpisodeStore.open(path, mode="a")
        if store.spec.env_id != ENV_ID:
            raise D2BCError(f"{path}: holds {store.spec.env_id!r} episodes, not {ENV_ID!r}")
        return store
    return EpisodeStore.create(path, carracing_spec(), metadata)


def record_episode(
    env: gym.Env, writer: EpisodeWriter, act: Callable[[np.ndarray], np.ndarray], seed: int
) -> float:
    """Drive one track with `act(frame)`, writing every step; returns the episode's score."""
    obs, _ = env.reset(seed=seed)
    score, done = 0.0, False
    while not done:
        action = np.asarray(act(obs), np.float32)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        writer.add(obs, action, reward=reward, track_seed=seed)
        score += float(reward)
        obs, done = next_obs, terminated or truncated
    return score


def collect_expert(
    path: str | Path,
    episodes: int,
    seeds: Iterable[int],
    min_score: float = SUCCESS_SCORE,
    progress: bool = True,
) -> tuple[EpisodeStore, list[dict]]:
    """Keep the expert's first `episodes` episodes scoring above `min_score`, trying `seeds` in
    order; a resumed collection continues after the last seed it had tried."""
    path = Path(path)
    seeds = list(seeds)
    meta = {"expert": "CarRacingExpert", "min_score": min_score, "first_seed": seeds[0]}
    store = open_store(path, meta)
    store.require_metadata(meta)
    tried = store.metadata.get("tried", [])
    env, expert = make_carracing(), CarRacingExpert()
    bar = tqdm(total=episodes, initial=store.num_episodes, desc="expert episodes",
               disable=not progress)  # fmt: skip
    # A crash between an episode's commit and the record of its seed: its steps say it.
    done_seeds = {t["seed"] for t in tried} | {int(s) for s in np.unique(store.read("track_seed"))}
    for seed in seeds:
        if store.num_episodes >= episodes:
            break
        if seed in done_seeds:
            continue
        writer = EpisodeWriter(store)

        def act(_frame: np.ndarray) -> np.ndarray:
            return expert.act()

        env.reset(seed=seed)
        expert.reset(env)
        score = record_episode(env, writer, act, seed)
        kept = score > min_score
        writer.commit() if kept else writer.discard()
        tried.append({"seed": seed, "score": round(score, 2), "kept": kept})
        store.update_metadata({"tried": tried})
        bar.update(int(kept))
    bar.close()
    env.close()
    if store.num_episodes < episodes:
        raise D2BCError(
            f"{path}: only {store.num_episodes} of {episodes} episodes above {min_score}"
        )
    return store, tried


HEADLESS_DRIVERS = ("offscreen", "dummy")  # SDL video drivers that show nothing


class Keyboard:
    """Arrow keys -> (steer, gas, brake), from pygame key events; draws the frame it is given."""

    def __init__(self, scale: int = 6, fps: int = 50, script: Callable[[int], list] | None = None):
        import pygame

        self.pygame = pygame
        try:
            pygame.display.init()  # the window and its key events; no audio
            self.screen = pygame.display.set_mode((96 * scale, 96 * scale))
        except pygame.error as exc:  # e.g. SDL_VIDEODRIVER set to a driver SDL lacks, or ""
            driver = os.environ.get("SDL_VIDEODRIVER")
            why = str(exc)
            if driver is not None:
                why += f"; SDL_VIDEODRIVER is {driver!r}: unset it, or name a driver SDL has"
            pygame.quit()
            raise D2BCError(f"teleop needs a display to show the track (pygame: {why})") from exc
        driver = pygame.display.get_driver()
        if script is None and driver in HEADLESS_DRIVERS:
            pygame.quit()  # nobody could see the track or press a key: refuse, record nothing
            raise D2BCError(
                f"teleop needs a display: SDL chose its {driver!r} video "
                "driver (no DISPLAY or WAYLAND_DISPLAY); run it in a desktop session"
            )
        pygame.display.set_caption(
            "d2bc CarRacing teleop: arrows drive, Backspace discards, Esc stops"
        )
        self.scale, self.fps, self.script = scale, fps, script
        self.clock = pygame.time.Clock()
        self.pressed: set[int] = set()
        self.step = 0

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        pg = self.pygame
        if self.script is not None:
            for event in self.script(self.step):
                pg.event.post(event)
        self.step += 1
        for event in pg.event.get():
            if event.type == pg.QUIT or (event.type == pg.KEYDOWN and event.key == pg.K_ESCAPE):
                raise StopRecording
            if event.type == pg.KEYDOWN and event.key == pg.K_BACKSPACE:
                raise DiscardEpisode
            if event.type == pg.KEYDOWN:
                self.pressed.add(event.key)
            elif event.type == pg.KEYUP:
                self.pressed.discard(event.key)
        surface = pg.surfarray.make_surface(np.ascontiguousarray(frame.transpose(1, 0, 2)))
        self.screen.blit(pg.transform.scale(surface, self.screen.get_size()), (0, 0))
        pg.display.flip()
        if self.fps:
            self.clock.tick(self.fps)
        keys = self.pressed
        steer = (pg.K_RIGHT in keys) - (pg.K_LEFT in keys)
        return np.array([steer, float(pg.K_UP in keys), 0.8 * (pg.K_DOWN in keys)], np.float32)

    def close(self) -> None:
        self.pygame.quit()


def teleop(
    path: str | Path,
    episodes: int,
    seed: int = 0,
    min_score: float | None = None,
    keyboard: Keyboard | None = None,
) -> EpisodeStore:
    """Record up to `episodes` human episodes on tracks seed, seed + 1, ...; an episode is
    kept when it ends (and scores above `min_score`, if given)."""
    path = Path(path)
    keyboard = keyboard or Keyboard()  # a missing display is refused before the store exists
    store = open_store(path, {"expert": "human (keyboard teleop)"})
    env = make_carracing()
    try:
        for i in range(episodes):
            writer = EpisodeWriter(store)
            try:
                score = record_episode(env, writer, keyboard, seed + i)
            except DiscardEpisode:
                writer.discard()
                print(f"track {seed + i}: discarded")
                continue
            except StopRecording:
                writer.discard()
                break
            if min_score is None or score > min_score:
                writer.commit()
                print(f"track {seed + i}: score {score:.1f}, kept ({store.num_episodes} episodes)")
            else:
                writer.discard()
                print(f"track {seed + i}: score {score:.1f} <= {min_score}, discarded")
    finally:
        keyboard.close()
        env.close()
    return store
