"""The tests' network namespaces: opm_control/tools/netns.py (moved there so the closed-loop
tool can use it too); this module keeps the tests' import (`from netns import ...`)."""
from opm_control.tools.netns import (CLONE_NEWNET, PREFIX, NetNamespace,  # noqa: F401
                                     Unavailable)
