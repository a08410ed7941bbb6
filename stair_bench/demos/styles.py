"""Demonstration styles (paper Sec. 3.1): one transform over any task's plan.

Both styles keep the plan's transport segments as they are, except where an offset episode's
carry ends. They differ in the alignment:

* fluent: an efficient expert. The final approach runs at transport pace and the insertion
  is one direct push at the plan's speed.
* deliberate: stops above the target and looks, comes in slowly in steps, pauses at contact,
  and pushes or turns at `align_scale` of the plan's speed. In a fraction of episodes
  (`offset_prob`) the carry ends with a mild offset in position and angle, as a teleoperator's
  coarse transport does; the alignment starts from there: it comes in on that line, stops
  short of contact, moves back and over onto the target's line in one motion, and comes in
  again.
* deliberate_no_offset, deliberate_no_pause: the deliberate style without its offset carries
  (so without recoveries), or without any of its pauses: ablations that tell which part of
  deliberate data a policy learns from.
* deliberate_dart: deliberate's executed motion, each frame labelled with the corrective
  controller's command toward the nominal plan (`Segment.nominal`, `TcpServo.label`), the
  executed actions kept beside the labels.
* deliberate_human: a careful human operator (`HumanMotor`): noisy minimum-jerk reaches timed
  by Fitts' law, corrected after a reaction delay; no scripted offsets.

No alignment motion moves away from the target: the offset is already there when the
alignment starts (the offset line is read from where the carry left the object), so a policy
that sees the state sees why each correction is made. The style of sessions 9-10 made its
offsets and small side-steps in random directions from an aligned pose instead; state
policies trained on it hunted around the target. Its rows are published as
`deliberate_random`; it runs at commit b03c35f.

A style never changes where a plan ends up, only how it gets there, so success stays with
the plan and the alignment fraction is what the style changes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from stair_bench.errors import UnknownNameError
from stair_bench.geometry import body_pose
from stair_bench.tasks.plan import RELEASE_PAUSE, TRANSPORT_SPEED, Segment, shifted


@dataclasses.dataclass(frozen=True)
class HumanMotor:
    """A careful teleoperator's motor and visual parameters (the deliberate_human style): the
    ranges each episode draws its operator from, uniformly.

    * Reaches follow the minimum-jerk profile (Flash and Hogan 1985) and last as Fitts' law
      says, MT = a + b log2(D / W + 1) in MacKenzie's (1992) form, with W twice the fit's
      capture range: slower where the tolerance is tighter. `fitts_a` and `fitts_b` span the
      intercepts and slopes reported for aimed hand and stylus movements (MacKenzie 1992:
      b of roughly 0.1-0.2 s/bit).
    * Motor noise is signal-dependent (Harris and Wolpert 1998): a reach's endpoint misses its
      aim by zero-mean Gaussian noise whose SD grows in proportion to the reach, `endpoint_cv`
      of its amplitude across the approach (van Beers, Haggard and Wolpert 2004 measure
      endpoint SDs of a few percent of the reach), and its orientation by `angle_sd` degrees.
      Nothing is scripted off target: every deviation is this noise.
    * Corrections are visual and late: an error is seen only `reaction_delay` after a move
      ends (visual feedback latency, about 0.15-0.25 s), and corrected by a further, smaller
      submovement if it exceeds what the operator accepts (`accept` of the capture range;
      Meyer et al. 1988's optimised submovements), each with its own noise.
    * Before the push, and after each correction, the operator dwells `check_pause` beyond
      the reaction delay to check the fit, as a person does before committing to contact.
    """

    reaction_delay: tuple[float, float] = (0.15, 0.25)  # [s]
    fitts_a: tuple[float, float] = (0.10, 0.25)  # [s]
    fitts_b: tuple[float, float] = (0.10, 0.20)  # [s/bit]
    endpoint_cv: tuple[float, float] = (0.02, 0.05)  # endpoint SD across the approach / reach amplitude
    angle_sd: tuple[float, float] = (0.5, 2.0)  # [deg] orientation error of each reach
    accept: tuple[float, float] = (0.3, 0.5)  # share of the capture range (and angle tolerance) left uncorrected
    check_pause: tuple[float, float] = (0.2, 0.5)  # [s]
    max_corrections: int = 4

    def draw(self, rng: np.random.Generator) -> dict[str, float]:
        """One operator: a value from each range."""
        return {
            f.name: float(rng.uniform(*getattr(self, f.name)))
            for f in dataclasses.fields(self)
            if isinstance(getattr(self, f.name), tuple)
        }


@dataclasses.dataclass(frozen=True)
class Style:
    name: str
    align_scale: float  # the insertion push runs at this fraction of the plan's speed
    approach_speed: float  # [m/s] of the final approach to the insertion start
    hover: float = 0.0  # [m] the approach first stops this far further out, and looks
    look_pause: float = 0.0  # [s] paused there
    steps_in: int = 1  # the approach stops once on the way and the push is made in this many steps...
    step_pause: float = 0.0  # [s] ...with this pause after each (at contact once touching)
    offset_prob: float = 0.0  # fraction of episodes whose carry ends offset, then recover
    offset_m: tuple[float, float] = (0.0, 0.0)  # [m] 1-2 capture ranges, kept within these bounds
    offset_deg: tuple[float, float] = (0.0, 0.0)  # and of its angle [deg]
    release_pause: float = RELEASE_PAUSE
    #: label each frame with the corrective controller's command toward the nominal plan, and
    #: keep the executed action beside it (DART: noise in what is executed, clean labels)
    dart: bool = False
    #: a model of a careful human operator instead of the scripted deliberate alignment
    human: HumanMotor | None = None

    def episode(self, rng: np.random.Generator, data: mujoco.MjData | None = None) -> StyledEpisode:
        """The style's choices for one episode (offset or not), drawn from `rng`; `data` is
        the simulation it runs in, read for where an offset carry actually ended."""
        return StyledEpisode(self, rng, offset=bool(rng.random() < self.offset_prob), data=data)


FLUENT = Style("fluent", align_scale=1.0, approach_speed=0.2, look_pause=0.15, release_pause=0.15)
DELIBERATE = Style(
    "deliberate",
    align_scale=0.25,
    approach_speed=0.02,
    hover=0.03,
    look_pause=0.45,
    steps_in=4,
    step_pause=0.3,
    offset_prob=0.5,
    offset_m=(0.004, 0.012),
    offset_deg=(3.0, 6.0),
    release_pause=0.6,
)
# Ablations of the deliberate style, each without one of its parts (same seeds, same scenes; the
# benchmark's own question, not the paper's: which part of deliberate data teaches, or hurts).
#: never carried off target, so never a recovery: its pace, stops, looks and stepped push only
DELIBERATE_NO_OFFSET = dataclasses.replace(DELIBERATE, name="deliberate_no_offset", offset_prob=0.0)
#: its offsets, recoveries, slow approach and stepped push, with no dwell anywhere: a paused pose
#: and a moving one look alike to a policy that sees no velocities
DELIBERATE_NO_PAUSE = dataclasses.replace(
    DELIBERATE, name="deliberate_no_pause", look_pause=0.0, step_pause=0.0, release_pause=FLUENT.release_pause
)
#: the deliberate style's executed motion (carries, pauses, corrections) with labels that never
#: move away from the plan: where a frame was carried off target, its label is what a corrective
#: controller commands from there toward the nominal plan (Laskey et al. 2017, DART)
DELIBERATE_DART = dataclasses.replace(DELIBERATE, name="deliberate_dart", dart=True)
#: a careful human operator (`HumanMotor`): no scripted offsets, the deviations are its motor
#: noise, corrected once seen; the release pause is deliberate's
DELIBERATE_HUMAN = Style(
    "deliberate_human", align_scale=0.25, approach_speed=0.02, release_pause=0.6, human=HumanMotor()
)
STYLES: dict[str, Style] = {
    s.name: s
    for s in (FLUENT, DELIBERATE, DELIBERATE_NO_OFFSET, DELIBERATE_NO_PAUSE, DELIBERATE_DART, DELIBERATE_HUMAN)
}


def get_style(name: str) -> Style:
    if name not in STYLES:
        raise UnknownNameError("style", name, STYLES)
    return STYLES[name]


def _across(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random unit vector perpendicular to `axis`."""
    v = rng.normal(size=3)
    v -= (v @ axis) * axis
    return v / np.linalg.norm(v)


class StyledEpisode:
    """Applies a style to one episode's plan, segment by segment."""

    def __init__(self, style: Style, rng: np.random.Generator, offset: bool, data: mujoco.MjData | None = None) -> None:
        self.style, self.rng, self.offset, self.data = style, rng, offset, data
        self._carried_off = False  # the carry ended off target...
        self._recovered = False  # ...and the offset approach has been made
        #: the episode's operator (deliberate_human), drawn after the offset choice
        self.operator = style.human.draw(rng) if style.human is not None else None
        self.corrections = 0  # submovements made after a seen error (deliberate_human)

    def apply(self, seg: Segment) -> Iterator[Segment]:
        st = self.style
        if self.operator is not None and seg.insertion is not None:
            yield from self._human(seg)
            return
        if seg.phase != "alignment":
            if seg.insertion is not None and self.offset and not self._carried_off:
                yield self._carry_off(seg)
            else:
                yield seg
            return
        if seg.insertion is None:  # a release, a turn of the key: slower, and a look after
            if seg.name == "release":
                yield dataclasses.replace(seg, pause=st.release_pause)
            else:
                yield dataclasses.replace(seg, speed=seg.speed * st.align_scale, pause=seg.pause + st.step_pause)
            return
        if seg.name == "approach":
            yield from self._approach(seg)
        else:
            yield from self._push(seg)

    # --- deliberate_human ------------------------------------------------------------------------
    def _held(self, seg: Segment) -> tuple[np.ndarray, np.ndarray]:
        """The held object's world pose now, and the TCP's pose in its frame."""
        if self.data is None:
            raise ValueError(f"{self.style.name} needs the simulation it runs in: style.episode(rng, data)")
        grip = seg.track if seg.track is not None else seg.insertion.grip
        return body_pose(self.data, self.data.model.body(grip.body).id), grip.tcp_in_object

    def _noisy(self, seg: Segment, tcp: np.ndarray, amplitude: float) -> np.ndarray:
        """`tcp` as the operator's reach lands: off across the approach by zero-mean noise of
        SD proportional to the reach, and turned about the fit's angular axis (or across)."""
        op, ins = self.operator, seg.insertion
        across = self.rng.normal(size=3) * op["endpoint_cv"] * amplitude
        across -= (across @ ins.approach) * ins.approach
        axis = ins.angle_axis if ins.angle_axis is not None else _across(ins.approach, self.rng)
        turn = Rotation.from_rotvec(np.deg2rad(self.rng.normal() * op["angle_sd"]) * np.asarray(axis))
        out = shifted(tcp, across)
        out[:3, :3] = turn.as_matrix() @ tcp[:3, :3]
        return out

    def _fitts(self, seg: Segment) -> tuple[float, float, float]:
        op = self.operator
        return (op["fitts_a"], op["fitts_b"], 2.0 * seg.insertion.clearance)

    def _look(self, seg: Segment, extra: float = 0.0) -> Segment:
        """Hold still until the last move's result has been seen, and check it."""
        op = self.operator
        return dataclasses.replace(
            seg, name="look", targets={}, gripper={}, pause=op["reaction_delay"] + extra, fitts=None
        )

    def _human(self, seg: Segment) -> Iterator[Segment]:
        """The careful operator's version of a segment that serves an insertion."""
        op, ins = self.operator, seg.insertion
        ((side, target),) = seg.targets.items() if seg.targets else ((None, None),)
        if seg.phase != "alignment":  # the carry over the target: a reach, which lands a little off
            obj, tcp_in_obj = self._held(seg)
            amplitude = float(np.linalg.norm((target @ np.linalg.inv(tcp_in_obj))[:3, 3] - obj[:3, 3]))
            yield dataclasses.replace(seg, targets={side: self._noisy(seg, target, amplitude)})
            return
        if seg.name != "approach":  # the push (and a turn of the key): Fitts-timed, on the line
            yield self._look(seg, op["check_pause"])
            yield dataclasses.replace(seg, fitts=self._fitts(seg), pause=seg.pause + op["reaction_delay"])
            return
        yield self._look(seg, op["check_pause"])  # over the target: where is it?
        obj, tcp_in_obj = self._held(seg)
        aim = target @ np.linalg.inv(tcp_in_obj)  # the object at the start of the push
        amplitude = float(np.linalg.norm(aim[:3, 3] - obj[:3, 3]))
        yield dataclasses.replace(
            seg, targets={side: self._noisy(seg, target, amplitude)}, fitts=self._fitts(seg), pause=0.0
        )
        for _ in range(self.style.human.max_corrections):
            yield self._look(seg, op["check_pause"])
            obj, _ = self._held(seg)
            error = obj[:3, 3] - aim[:3, 3]
            depth = (error @ ins.approach) * ins.approach  # along the line: where it is, not an error
            across = error - depth
            angle = Rotation.from_matrix(obj[:3, :3] @ aim[:3, :3].T).magnitude()
            tight = ins.angle_tolerance if ins.angle_tolerance is not None else np.deg2rad(5.0)
            if np.linalg.norm(across) <= op["accept"] * ins.clearance and angle <= op["accept"] * tight:
                break
            self.corrections += 1
            on_line = shifted(aim, depth) @ tcp_in_obj  # the object put on the line where it is
            yield dataclasses.replace(
                seg, name="correct", targets={side: self._noisy(seg, on_line, float(np.linalg.norm(across)))},
                fitts=self._fitts(seg), pause=0.0,
            )  # fmt: skip
        if seg.pause:  # the plan's settle before a tight push
            yield dataclasses.replace(self._look(seg), pause=seg.pause)

    def _carry_off(self, seg: Segment) -> Segment:
        """The carry to the first insertion, ended off target: along the fit's tightest
        direction by one to two capture ranges, and turned (about the fit's angular axis where
        it has one)."""
        st, ins = self.style, seg.insertion
        size = float(np.clip(self.rng.uniform(1.0, 2.0) * ins.clearance, *st.offset_m))
        shift = size * self.rng.choice([-1.0, 1.0]) * np.asarray(ins.offset_dir, float)
        angle = np.deg2rad(self.rng.uniform(*st.offset_deg)) * self.rng.choice([-1.0, 1.0])
        axis = ins.angle_axis if ins.angle_axis is not None else _across(ins.approach, self.rng)
        self._carried_off = True
        ((side, target),) = seg.targets.items()
        off = shifted(target, shift)
        off[:3, :3] = Rotation.from_rotvec(angle * np.asarray(axis)).as_matrix() @ target[:3, :3]
        # a pause for the arm to settle where it went: the alignment starts from where it stops
        return dataclasses.replace(
            seg, name="carry (off target)", targets={side: off}, pause=max(seg.pause, st.step_pause),
            nominal={side: target} if st.dart else None,
        )  # fmt: skip

    def _arrived(self, seg: Segment, target: np.ndarray) -> np.ndarray:
        """The TCP pose on the approach line through where the carry actually left the held
        object: its goal moved across the approach (not along it) to where the object is now,
        and turned as it is now. Read from the object, not the TCP, since the approach tracks
        the object (a grasp that shifted in the carry would otherwise be a move)."""
        approach = seg.insertion.approach
        now, tcp_in_object = self._held(seg)
        goal = target @ np.linalg.inv(tcp_in_object)
        across = now[:3, 3] - goal[:3, 3]
        now[:3, 3] = goal[:3, 3] + across - (across @ approach) * approach
        return now @ tcp_in_object

    def _approach(self, seg: Segment) -> Iterator[Segment]:
        """Stop `hover` further out and look; come in slowly, stopping once on the way. After
        an offset carry the first approach comes in on the line the carry ended on, stops
        short of contact, and moves back and over onto the target's line in one motion."""
        st, ins = self.style, seg.insertion
        ((side, target),) = seg.targets.items()
        back = -ins.approach
        off = self._carried_off and not self._recovered
        line = self._arrived(seg, target) if off else target

        def nominal(pose: np.ndarray) -> dict[str, np.ndarray] | None:  # the same move on the target's line
            return {side: pose} if off and st.dart else None

        if st.hover:
            yield dataclasses.replace(
                seg,
                name="hover",
                targets={side: shifted(line, st.hover * back)},
                speed=TRANSPORT_SPEED / 2,
                pause=st.look_pause,
                nominal=nominal(shifted(target, st.hover * back)),
            )
            if st.steps_in > 1:  # a stop halfway down
                yield dataclasses.replace(
                    seg,
                    name="halfway",
                    targets={side: shifted(line, st.hover / 2 * back)},
                    speed=st.approach_speed,
                    pause=st.step_pause / 2,
                    nominal=nominal(shifted(target, st.hover / 2 * back)),
                )
        if off:
            self._recovered = True
            yield dataclasses.replace(
                seg, name="approach offset", targets={side: line}, speed=st.approach_speed, pause=st.look_pause,
                nominal=nominal(target),
            )  # fmt: skip
            yield dataclasses.replace(
                seg,
                name="recover",
                targets={side: shifted(target, st.hover / 3 * back)},
                speed=st.approach_speed / 2,
                pause=st.step_pause / 2,
            )
        yield dataclasses.replace(seg, speed=st.approach_speed, pause=max(st.look_pause, seg.pause))

    def _push(self, seg: Segment) -> Iterator[Segment]:
        """The push in `steps_in` steps along its line, pausing after each (the object is
        tracked, so each step also takes up what the last left of the error)."""
        st = self.style
        ((side, end),) = seg.targets.items()
        speed = seg.speed * st.align_scale
        if st.steps_in <= 1:
            yield dataclasses.replace(seg, speed=speed, pause=st.step_pause)
            return
        start = seg.origin
        for k in range(1, st.steps_in + 1):
            way = end.copy()
            way[:3, 3] = start[:3, 3] + k / st.steps_in * (end[:3, 3] - start[:3, 3])
            yield dataclasses.replace(
                seg, name=f"{seg.name} {k}/{st.steps_in}", targets={side: way}, speed=speed, pause=st.step_pause
            )
