"""Captions for procedural sequences: several phrasings per interaction, filled from its details."""

from __future__ import annotations

import numpy as np

_TEMPLATES = {
    "lift_carry": [
        "a person lifts a {obj} with both hands, carries it {walk} and puts it down",
        "someone picks up the {obj}, walks {walk} holding it and sets it back on the floor",
        "the person bends down, grabs the {obj} by its sides, carries it {walk} and places it on the ground",
        "a human raises a {obj} from the floor, moves it {walk} and lowers it again",
    ],
    "push": [
        "a person pushes the {obj} {walk} along the floor",
        "someone leans on a {obj} and slides it {walk}",
        "the person puts both hands on the {obj} and pushes it {walk}",
        "a human shoves the {obj} across the ground {walk}",
    ],
    "sit": [
        "a person sits down on the {obj} and then stands up again",
        "someone lowers themselves onto a {obj}, rests for a moment and gets up",
        "the person takes a seat on the {obj}, supporting themselves with both hands, then rises",
        "a human sits on the {obj} for a while before standing back up",
    ],
    "drink": [
        "a person picks up a {obj} with the {hand} hand, drinks from it and puts it back",
        "someone bends down for the {obj}, takes a sip and sets it down again",
        "the person lifts the {obj} to their mouth with one hand, drinks, then returns it to the floor",
        "a human grabs a {obj} with the {hand} hand, has a drink and places it back on the ground",
    ],
    "pour": [
        "a person picks up a {obj} with the {hand} hand, pours from it and puts it back",
        "someone lifts the {obj}, tilts it to pour something out and sets it down",
        "the person grabs the {obj} from the floor, pours with the {hand} hand and returns it",
        "a human raises a {obj}, tips it over as if pouring, then lowers it to the ground",
    ],
    "carry_furniture": [
        "a person lifts the {obj} by its seat, carries it {walk} and puts it down",
        "someone picks up a {obj} with both hands, moves it {walk} and sets it on the floor",
        "the person grabs the {obj} from underneath, walks {walk} with it and places it down",
        "a human carries a {obj} {walk} before lowering it to the ground",
    ],
}


def _walk_words(distance: float, turn_deg: float) -> str:
    length = "a few steps" if distance < 1.2 else "a short distance" if distance < 2.0 else "across the room"
    if turn_deg > 25:
        return f"{length} while turning left"
    if turn_deg < -25:
        return f"{length} while turning right"
    return f"{length} forward"


def captions(action: str, category: str, rng: np.random.Generator, *, distance: float = 0.0,
             turn_deg: float = 0.0, hand: str = "right") -> list[str]:
    """1-3 distinct captions for one sequence."""
    templates = _TEMPLATES[action]
    n = int(rng.integers(1, 4))
    picks = rng.choice(len(templates), size=n, replace=False)
    walk = _walk_words(distance, turn_deg)
    return [templates[i].format(obj=category, walk=walk, hand=hand) for i in sorted(picks)]
