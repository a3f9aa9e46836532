"""
The one conversion of a time in integer nanoseconds to the math's float seconds.

The live nodes (message stamps, the ROS clock) and the bag tools (stamps, log times) both go
through :func:`ns_to_seconds`, so that a sample has the same time, to the last bit, live and in
replay.
"""

#: nanoseconds per second
NS_PER_S = 1_000_000_000


def ns_to_seconds(nanoseconds: int) -> float:
    """
    Return a time in integer nanoseconds as float seconds, correctly rounded.

    Python's true division of two integers rounds the exact quotient once, so the result is the
    float nearest to ``nanoseconds`` / 10^9 at any magnitude (an epoch stamp too); the sum
    ``sec + nanosec * 1e-9`` rounds twice and misses it by an ulp on many stamps.

    :param nanoseconds: ns (an int, or anything ``int()`` takes exactly)
    """
    return int(nanoseconds) / NS_PER_S


def stamp_seconds(sec: int, nanosec: int) -> float:
    """
    Return a ``builtin_interfaces/Time``'s fields as float seconds, as :func:`ns_to_seconds`.

    :param sec: s
    :param nanosec: ns, 0 to 10^9 - 1
    """
    return ns_to_seconds(int(sec) * NS_PER_S + int(nanosec))
