import pytest

from bellabot.common.backoff import Backoff

pytestmark = pytest.mark.unit


def test_waits_double_up_to_the_most_and_start_again_after_a_reset() -> None:
    backoff = Backoff(0.05, 0.3)
    assert [backoff.next_s() for _ in range(5)] == [0.05, 0.1, 0.2, 0.3, 0.3]
    backoff.reset()
    assert backoff.next_s() == 0.05


@pytest.mark.parametrize(("first_s", "most_s"), [(0.0, 1.0), (-0.1, 1.0), (0.5, 0.2)])
def test_a_wait_that_is_not_positive_or_a_most_below_the_first_is_refused(
    first_s: float, most_s: float
) -> None:
    with pytest.raises(ValueError, match="backoff"):
        Backoff(first_s, most_s)
