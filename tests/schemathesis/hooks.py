"""scripts/schemathesis's own check: a reply to one clinic's coordinator or microscope never
carries anything of the other clinic whose data the server also holds (its sample id, its scan's
id, its microscope's and coordinator's names), whatever schemathesis sends."""

import os

import schemathesis

# Comma-separated, set by scripts/schemathesis once the other clinic's data exists.
FORBIDDEN = [s for s in os.environ.get("BLOODSCAN_OTHER_CLINIC", "").split(",") if s]


@schemathesis.check
def another_clinics_data_never_shows(ctx, response, case):
    """Fail on any reply that names the other clinic's scan, sample, microscope or people."""
    text = response.content.decode("utf-8", "replace") if response.content else ""
    for secret in FORBIDDEN:
        if secret in text:
            raise AssertionError(
                f"the other clinic's {secret!r} is in the reply to {case.method} {case.formatted_path}"
            )
