"""The old home of ``make_sources`` (now ``navd.gnss.factory``); delete once nothing imports it."""

from navd.gnss.factory import make_sources  # noqa: F401  kept for navd.app.daemon until the integration
