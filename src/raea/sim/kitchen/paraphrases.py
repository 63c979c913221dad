"""Five natural-language instruction paraphrases for each kitchen task (paper §3.2: the instruction is one
of the retriever's query modalities). Each names the appliance and the motion as a person would ask for it;
task names themselves are not used as sentences."""

from __future__ import annotations

from raea.sim.kitchen.tasks import check_task

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "slide-cabinet": (
        "slide the cabinet door open",
        "open the sliding door of the wall cabinet",
        "pull the sliding cupboard door to the right",
        "grab the handle and slide the cabinet open",
        "slide the upper right cabinet door sideways to open it",
    ),
    "left-hinge-door": (
        "open the left door of the hinged cabinet",
        "swing the left cabinet door open",
        "pull the left cupboard door open on its hinges",
        "grab the handle of the left door and swing it towards you",
        "open the left door of the upper left cupboard",
    ),
    "microwave": (
        "open the microwave",
        "pull the microwave door open",
        "swing the microwave's door open",
        "grab the microwave handle and open the door",
        "open the door of the microwave oven",
    ),
    "light-switch": (
        "turn on the light",
        "flip the light switch on",
        "push the light switch to the left",
        "switch on the kitchen light",
        "move the lever of the light switch to turn the light on",
    ),
    "bottom-burner": (
        "turn on the bottom burner",
        "turn the bottom left stove knob",
        "twist the knob of the front left burner",
        "rotate the lower left oven knob to light the burner",
        "switch on the front left burner of the stove",
    ),
}
"""Five paraphrases per task: the appliance and the motion, as a person would ask for it."""


def instructions(task: str) -> tuple[str, ...]:
    """Five natural-language paraphrases of ``task``.

    Raises:
        SimError: an unknown task (with a close match).
    """
    return INSTRUCTIONS[check_task(task)]
