"""Five natural-language instruction paraphrases for each of the 50 Meta-World v3 tasks.

Paper §3.2: the instruction i is one of the query modalities of the policy retriever, so text retrieval
is judged on these sentences. Each paraphrase says what a person would say to the robot, names the
object and the motion, and keeps the detail that tells a task from its near neighbours (from the top
vs from the front, with or without a wall, sideways vs straight, towards vs away from the robot).
Task names themselves are not used as sentences.
"""

from __future__ import annotations

from raea.errors import suggest
from raea.sim.base import SimError

INSTRUCTIONS: dict[str, tuple[str, ...]] = {
    "assembly-v3": (
        "Pick up the nut and fit it down over the peg to assemble them.",
        "Assemble the parts: grab the ring nut and place it onto the peg.",
        "Lift the nut by its handle and lower it down around the peg.",
        "Put the nut on the peg by carrying it over and dropping it down onto it.",
        "Grasp the round nut and slide it down onto the upright peg.",
    ),
    "basketball-v3": (
        "Pick up the ball and dunk it through the hoop.",
        "Grab the orange ball and drop it into the basket.",
        "Score a basket by carrying the ball over the hoop and letting it fall through.",
        "Lift the ball up to the rim and put it in the hoop.",
        "Take the ball and slam dunk it into the basketball hoop.",
    ),
    "bin-picking-v3": (
        "Pick the cube out of its bin and put it in the other bin.",
        "Move the block from one bin into the neighbouring bin.",
        "Grasp the small cube inside the first bin and drop it into the second bin.",
        "Transfer the block between the two bins: lift it out of one and place it in the other.",
        "Lift the little block out of the bin and set it down in the empty bin next to it.",
    ),
    "box-close-v3": (
        "Pick up the lid and put it on the box to close it.",
        "Grab the box lid by its handle and place it on top of the open box.",
        "Close the box by lifting its lid and setting it down over the opening.",
        "Cover the box: carry the lid over and lower it onto the box.",
        "Take the lid of the box and fit it on so the box is shut.",
    ),
    "button-press-topdown-v3": (
        "Press the button down from above.",
        "From above, push the button straight down with the gripper.",
        "Reach over the top of the button and press it downwards from above.",
        "Lower the hand from above onto the top of the button and press it down.",
        "Press down from the top on the button that points up.",
    ),
    "button-press-topdown-wall-v3": (
        "Reach over the wall and press the button down from above.",
        "The button is behind a wall: press it straight down from above.",
        "Go over the wall, then push the button downwards from the top.",
        "With a wall in the way, press the button down from above.",
        "Clear the wall and press down from the top on the upward-facing button.",
    ),
    "button-press-v3": (
        "Press the button on the front of the box by pushing it forward.",
        "Push the front button in horizontally, moving straight forward.",
        "Move forward and press the button on the front panel.",
        "Poke the front-facing button forwards until it clicks in.",
        "Press the button that faces you by pushing it forward.",
    ),
    "button-press-wall-v3": (
        "Push the front button forward horizontally, reaching around the short wall beside it.",
        "Press the button straight ahead on the front of the box, going around the wall.",
        "Reach around the wall and poke the front-facing button forwards, not downwards.",
        "Avoid the wall and press the button on the front of the box by pushing forward.",
        "Move around the wall, then push the front button in horizontally until it clicks.",
    ),
    "coffee-button-v3": (
        "Press the button on the coffee machine.",
        "Push the start button on the front of the coffee maker.",
        "Turn on the coffee machine by pressing its button.",
        "Poke the coffee machine's button to brew a coffee.",
        "Hit the button of the coffee maker with the gripper.",
    ),
    "coffee-pull-v3": (
        "Pull the mug back out from under the coffee machine.",
        "Grab the coffee mug and pull it away from the coffee machine, back towards you.",
        "Take the mug out from under the coffee machine's spout by pulling it backwards.",
        "Retrieve the cup from the coffee machine: pull it back out.",
        "Drag the mug backwards out of the coffee maker towards the robot.",
    ),
    "coffee-push-v3": (
        "Push the mug forward under the coffee machine's spout.",
        "Slide the coffee mug forward until it sits in the coffee machine.",
        "Push the cup away from you, into place under the coffee maker.",
        "Move the mug forwards into the coffee machine so it can be filled.",
        "Shove the coffee cup forward under the spout of the coffee maker.",
    ),
    "dial-turn-v3": (
        "Turn the dial half a turn.",
        "Rotate the knob on the dial around by 180 degrees.",
        "Spin the round dial with the gripper.",
        "Twist the dial knob until it points the other way.",
        "Grab the edge of the dial and rotate it round.",
    ),
    "disassemble-v3": (
        "Lift the nut up and off the peg.",
        "Take the nut apart from the peg by pulling it upwards off it.",
        "Grab the nut's handle and remove it from the peg.",
        "Disassemble the parts: pull the nut up off the peg.",
        "Unstack the nut from the peg and raise it clear of the peg.",
    ),
    "door-close-v3": (
        "Close the open door.",
        "Push the open door shut on its hinge.",
        "Swing the door shut.",
        "Shut the door by pushing it around until it is closed.",
        "Push the door back into its frame so it is shut.",
    ),
    "door-lock-v3": (
        "Lock the door by turning the lock knob down.",
        "Rotate the door's lock downwards to lock it.",
        "Push the lock on the door down so the door is locked.",
        "Turn the door lock down to the locked position.",
        "Secure the door: press its lock knob downwards.",
    ),
    "door-open-v3": (
        "Open the door by pulling its handle.",
        "Pull the door open on its hinge.",
        "Grab the door handle and swing the door open.",
        "Swing the closed door open towards you.",
        "Hook the door handle and pull until the door is open.",
    ),
    "door-unlock-v3": (
        "Unlock the door by turning the lock knob up.",
        "Rotate the door's lock upwards to unlock it.",
        "Lift the lock on the door up so the door is unlocked.",
        "Turn the door lock up to the unlocked position.",
        "Release the door: raise its lock knob upwards.",
    ),
    "drawer-close-v3": (
        "Close the drawer.",
        "Push the open drawer back in.",
        "Shut the drawer by pushing it closed.",
        "Push the drawer forward into the cabinet until it is shut.",
        "Push the pulled-out drawer all the way closed.",
    ),
    "drawer-open-v3": (
        "Open the drawer.",
        "Pull the drawer out by its handle.",
        "Grab the drawer handle and pull the drawer open towards you.",
        "Pull the closed drawer out of the cabinet.",
        "Pull on the drawer's handle until the drawer is open.",
    ),
    "faucet-close-v3": (
        "Turn the faucet off.",
        "Rotate the faucet handle to close the tap.",
        "Shut off the water by turning the faucet handle.",
        "Close the faucet by pushing its handle round to off.",
        "Turn the tap off so no water runs from the faucet.",
    ),
    "faucet-open-v3": (
        "Turn the faucet on.",
        "Rotate the faucet handle to open the tap.",
        "Start the water by turning the faucet handle.",
        "Open the faucet by pushing its handle round to on.",
        "Turn the tap on so water runs from the faucet.",
    ),
    "hammer-v3": (
        "Pick up the hammer and hammer the nail in.",
        "Grab the hammer and hit the nail until it goes in.",
        "Use the hammer to drive the nail into the wooden box.",
        "Take the hammer by its handle and knock the nail flush.",
        "Hammer in the nail that sticks out of the box.",
    ),
    "hand-insert-v3": (
        "Put the gripper into the hole in the table.",
        "Insert the robot hand down into the hole.",
        "Move the gripper over the hole and lower it in.",
        "Stick your hand inside the hole in the table.",
        "Reach down into the hole with the gripper.",
    ),
    "handle-press-side-v3": (
        "Press the side handle down.",
        "Push the handle on the side of the box downwards.",
        "Approach the handle from the side and press it down.",
        "Move to the side of the box and push its handle all the way down.",
        "Press down on the handle that sticks out to the side.",
    ),
    "handle-press-v3": (
        "Press the front handle down.",
        "Push the handle in front of you downwards.",
        "Put the gripper on top of the front handle and press it down.",
        "Push down on the handle facing you until it bottoms out.",
        "Press the front-facing handle all the way down.",
    ),
    "handle-pull-side-v3": (
        "Pull the side handle up.",
        "Lift the handle on the side of the box upwards.",
        "Approach the handle from the side and pull it up.",
        "Move to the side of the box and pull its handle all the way up.",
        "Pull up on the handle that sticks out to the side.",
    ),
    "handle-pull-v3": (
        "Pull the front handle up.",
        "Lift the handle in front of you upwards.",
        "Get the gripper under the front handle and pull it up.",
        "Pull up on the handle facing you until it reaches the top.",
        "Pull the front-facing handle all the way up.",
    ),
    "lever-pull-v3": (
        "Pull the lever up.",
        "Raise the lever arm by rotating it upwards.",
        "Swing the lever up through a quarter turn.",
        "Lift the lever until it stands upright.",
        "Rotate the lever up on its pivot.",
    ),
    "peg-insert-side-v3": (
        "Pick up the peg and insert it sideways into the hole.",
        "Grab the peg and push it sideways into the hole in the box.",
        "Insert the peg into the hole from the side.",
        "Lift the peg, line it up with the hole and slide it in sideways.",
        "Plug the peg sideways into the hole.",
    ),
    "peg-unplug-side-v3": (
        "Pull the peg sideways out of the hole.",
        "Unplug the peg from the side of the box.",
        "Grab the plugged-in peg and slide it out sideways.",
        "Remove the peg from its hole by pulling it out to the side.",
        "Unplug the peg that is stuck in the hole by pulling it sideways.",
    ),
    "pick-out-of-hole-v3": (
        "Pick the puck up out of the hole.",
        "Reach into the hole, grab the puck and lift it out.",
        "Take the puck out of the hole and raise it to the goal.",
        "Retrieve the puck sitting down inside the hole.",
        "Grasp the puck at the bottom of the hole and pull it up out of the hole.",
    ),
    "pick-place-v3": (
        "Pick up the puck and place it at the goal.",
        "Grab the puck and put it down at the target.",
        "Lift the puck and carry it to the goal point in the air.",
        "Move the puck to the goal by picking it up and placing it there.",
        "Take the small puck off the table and place it at the target position.",
    ),
    "pick-place-wall-v3": (
        "Pick up the puck, lift it over the wall and place it at the goal.",
        "Grab the puck and carry it over the wall to the target.",
        "Lift the puck over the wall and put it down at the goal.",
        "Pick the puck up high enough to clear the wall, then place it at the target.",
        "Take the puck over the wall and set it at the goal position.",
    ),
    "plate-slide-back-side-v3": (
        "Slide the plate sideways out of the net.",
        "Pull the plate out of the goal net, sliding it to the side.",
        "Take the plate out of the net by dragging it sideways.",
        "Drag the plate laterally out of the goal net to the side.",
        "Retrieve the plate from the net with a sideways slide.",
    ),
    "plate-slide-back-v3": (
        "Pull the plate straight out of the net towards you.",
        "Slide the plate out of the goal net straight towards the robot.",
        "Take the plate out of the net by dragging it directly towards you.",
        "Drag the plate out of the goal net in a straight line towards the robot.",
        "Retrieve the plate from the net, sliding it straight towards you.",
    ),
    "plate-slide-side-v3": (
        "Slide the plate sideways into the net.",
        "Push the plate into the goal net from the side.",
        "Slide the plate across the table sideways until it is in the net.",
        "Push the plate sideways along the table into the goal net.",
        "Put the plate into the net by sliding it sideways.",
    ),
    "plate-slide-v3": (
        "Slide the plate forward into the net.",
        "Push the plate straight ahead into the goal net.",
        "Slide the plate away from you along the table into the net.",
        "Push the plate forwards until it is inside the goal net.",
        "Put the plate into the net by sliding it straight forward.",
    ),
    "push-back-v3": (
        "Push the puck backwards towards the robot to the goal.",
        "Bring the puck back towards you along the table to the goal.",
        "Move the puck backwards over the table, towards the robot's base.",
        "Draw the puck backwards across the table to the goal spot near you.",
        "Drag the puck back towards the robot, keeping it on the table.",
    ),
    "push-v3": (
        "Push the puck along the table to the goal.",
        "Slide the puck across the table to the target without lifting it.",
        "Push the puck forward along the table until it reaches the goal.",
        "Nudge the puck over the table surface to the goal position.",
        "Move the puck to the target by pushing it along the table.",
    ),
    "push-wall-v3": (
        "Push the puck around the wall to the goal.",
        "Slide the puck along the table around the wall to the target.",
        "Push the puck past the wall, keeping it on the table, to the goal.",
        "Get the puck to the goal behind the wall by pushing it around the wall.",
        "Push the puck around the side of the wall without lifting it.",
    ),
    "reach-v3": (
        "Reach the goal position with the gripper.",
        "Move the robot hand to the goal point.",
        "Bring the gripper to the target point in the air.",
        "Go to the goal location with the gripper without touching anything.",
        "Touch the goal point with the tip of the robot hand.",
    ),
    "reach-wall-v3": (
        "Reach over the wall to the goal position with the gripper.",
        "Move the robot hand over the wall to the goal point.",
        "Bring the gripper around the wall to the target point.",
        "Avoid the wall and go to the goal location with the gripper.",
        "Get the hand past the wall and touch the goal point.",
    ),
    "shelf-place-v3": (
        "Pick up the block and place it on the shelf.",
        "Grab the cube and put it up onto the shelf.",
        "Lift the block and set it down on the shelf in front of you.",
        "Put the block away on the wooden shelf.",
        "Move the cube from the table onto the shelf.",
    ),
    "soccer-v3": (
        "Kick the soccer ball into the goal.",
        "Push the football into the net.",
        "Score a goal by knocking the soccer ball into the goal.",
        "Shove the ball into the soccer goal.",
        "Get the football into the goal by pushing it.",
    ),
    "stick-pull-v3": (
        "Grab the stick and use it to pull the thermos back towards you.",
        "Pick up the stick, hook the thermos handle and pull it back.",
        "Use the stick as a tool to pull the thermos closer to you.",
        "Take the stick and drag the thermos back towards the robot with it.",
        "Hook the thermos with the stick and pull it in towards you.",
    ),
    "stick-push-v3": (
        "Grab the stick and use it to push the thermos away from you.",
        "Pick up the stick and shove the thermos forward with it.",
        "Use the stick as a tool to push the thermos forward to the goal.",
        "Take the stick and push the thermos away from the robot with it.",
        "Push the thermos forwards, away from you, using the stick.",
    ),
    "sweep-into-v3": (
        "Sweep the puck into the hole.",
        "Push the puck across the table into the hole.",
        "Slide the puck along the table until it drops into the hole.",
        "Sweep the cube along the table top into the hole in the middle.",
        "Brush the puck over to the hole so it falls in.",
    ),
    "sweep-v3": (
        "Sweep the puck off the table.",
        "Push the puck off the edge of the table.",
        "Slide the puck sideways until it falls off the edge of the table.",
        "Clear the puck off the table top by sweeping it over the edge.",
        "Knock the cube off the edge of the table.",
    ),
    "window-close-v3": (
        "Close the window.",
        "Slide the window shut.",
        "Push the open window closed.",
        "Slide the window pane sideways to close it.",
        "Shut the sliding window by pushing its handle.",
    ),
    "window-open-v3": (
        "Open the window.",
        "Slide the window open.",
        "Push the closed window open.",
        "Slide the window pane sideways to open it.",
        "Open the sliding window by pushing its handle.",
    ),
}
"""Task name -> five paraphrases."""


def instructions(task: str) -> tuple[str, ...]:
    """Returns the five paraphrases for a Meta-World v3 task.

    Args:
        task: a task name such as ``"drawer-open-v3"``.

    Raises:
        SimError: for an unknown task (the message suggests a close match).
    """
    try:
        return INSTRUCTIONS[task]
    except KeyError:
        raise SimError(
            f"no instructions for unknown Meta-World task {task!r}.{suggest(task, INSTRUCTIONS)}"
        ) from None
