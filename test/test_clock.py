"""One time conversion: a stamp is the same float live (the nodes) and in replay (the bag)."""

from fractions import Fraction

from manip_observer.bag.bagfile import ns_to_sec, stamp_to_sec
from manip_observer.bag.cdr import decode_joint_state, encode_joint_state
from manip_observer.core.clock import ns_to_seconds
from manip_observer.ros.messages import ns_to_stamp, stamp_to_seconds

#: a 150 Hz sample grid from 0 s, 10 minutes long, in integer ns (the sim arm's rounding)
GRID = [(k * 10**9 + 75) // 150 for k in range(150 * 600)]


def test_live_and_replay_give_the_same_float_for_every_stamp_of_a_150_hz_grid():
    for ns in GRID:
        # the reference: the exact quotient, rounded once to the nearest float
        exact = float(Fraction(ns, 10**9))
        live = stamp_to_seconds(ns_to_stamp(ns))            # observer_node, controller_node
        stamp = decode_joint_state(encode_joint_state(ns, ['a'], [0.0], [])).stamp_ns
        replay = ns_to_sec(stamp)                            # replay_bag, identify_model
        assert live == replay == exact == stamp_to_sec(ns_to_stamp(ns)), ns


def test_epoch_stamps_are_rounded_once():
    # past 2**53 ns (104 days) an int-to-float conversion before the division would round twice
    for ns in (1_700_000_000_000_000_000 + k * 6_666_667 for k in range(2000)):
        assert ns_to_seconds(ns) == float(Fraction(ns, 10**9)), ns
        assert stamp_to_seconds(ns_to_stamp(ns)) == ns_to_sec(ns) == ns_to_seconds(ns)
