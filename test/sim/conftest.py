"""Small seeded surveys shared by the simulator tests (built once per session: they are cheap,
the images render lazily)."""

import pytest

from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate


@pytest.fixture(scope='session')
def dense_survey():
    """2 strips x 4 images + 2 turn images over the dense layout."""
    return simulate(SurveyConfig(layout='dense', seed=11,
                                 flight=FlightConfig(strips=2, images_per_strip=4)))


@pytest.fixture(scope='session')
def utility_survey():
    return simulate(SurveyConfig(layout='utility', seed=12,
                                 flight=FlightConfig(strips=2, images_per_strip=3)))
