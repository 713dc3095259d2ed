"""Campaigns: TOML schema, sampling designs, seeding and expansion into runs.

Data flow (docs/develop.md): campaign TOML -> :func:`load_campaign` (validated, frozen
:class:`CampaignSpec`) -> :func:`sample_design` -> :func:`expand` (one plain-data
:class:`RunSpec` per run, with its own SeedSequence stream).
"""

from ncsverify.campaign.design import DesignTable, sample_design, unit_cube
from ncsverify.campaign.distributions import parse_distribution
from ncsverify.campaign.expand import (
    RunSpec,
    absolute_overrides,
    expand,
    expand_one,
    run_seed_sequence,
)
from ncsverify.campaign.schema import (
    INVARIANT_NAMES,
    CampaignSpec,
    InvariantSpec,
    load_campaign,
    parse_campaign,
)

__all__ = [
    "INVARIANT_NAMES",
    "CampaignSpec",
    "DesignTable",
    "InvariantSpec",
    "RunSpec",
    "absolute_overrides",
    "expand",
    "expand_one",
    "load_campaign",
    "parse_campaign",
    "parse_distribution",
    "run_seed_sequence",
    "sample_design",
    "unit_cube",
]
