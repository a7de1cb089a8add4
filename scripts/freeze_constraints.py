"""Write requirements/constraints.txt from the venv: every installed distribution, pinned.

Only distributions that pip installed (a ``.dist-info`` with an INSTALLER file) are listed; the
ROS wheels also carry ``.egg-info`` metadata of the ROS packages inside them (``rclpy``,
``std_msgs``, ...), which are no PyPI names and must not be pinned. Our own packages are left out.

Usage: ``.venv/bin/python scripts/freeze_constraints.py > requirements/constraints.txt``
"""

from __future__ import annotations

import sys
from importlib import metadata

HEADER = """\
# Every distribution in the tested environment (pip-installed ones only), pinned.
# Used as -c by runtime.txt: transitive dependencies stay at the versions that were tested.
# Regenerate after changing a pin in runtime.txt or dev.txt: make freeze
"""


def main() -> int:
    pins = {}
    for distribution in metadata.distributions():
        name = distribution.metadata['Name']
        installer = distribution.read_text('INSTALLER')
        if not name or not installer or name.lower().startswith('timo'):
            continue
        if name.lower() == 'pip' or distribution.read_text('direct_url.json'):
            continue
        pins[name.lower()] = f'{name}=={distribution.version}'
    sys.stdout.write(HEADER + ''.join(pins[key] + '\n' for key in sorted(pins)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
