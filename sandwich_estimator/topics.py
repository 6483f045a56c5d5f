"""Names and layouts of the ROS interface (DESIGN §5), shared by the nodes and the bag tools.

Names are relative so that one namespace per axis works; the estimator's own topics are
private (``~/state``), which under the default node name ``estimator`` are ``/estimator/…``.
"""

from __future__ import annotations

JOINT_STATES = 'joint_states'
TRUTH_STATE = 'truth/state'
TRUTH_ZONE = 'truth/zone'
TRUTH_BACKLASH = 'truth/backlash_output'
DRIVE_VOLTAGE = 'drive_voltage'

#: the estimator's private topics, relative to the node (``~/<name>``)
EST_STATE = 'state'
EST_COVARIANCE = 'covariance'
EST_ZONE = 'zone'
EST_BACKLASH = 'backlash_output'
EST_ZONE_PROBABILITIES = 'zone_probabilities'
EST_RESET = 'reset'
DIAGNOSTICS = '/diagnostics'

DEFAULT_SIMULATOR = 'simulator'
DEFAULT_ESTIMATOR = 'estimator'
DEFAULT_JOINT = 'x_axis'

#: Float64MultiArray layout labels of ``~/covariance`` (row-major n×n)
COVARIANCE_DIMS = ('rows', 'cols')

#: the Float64MultiArray layout label of ``~/zone_probabilities`` (one dim of size 3:
#: p(up), p(memory), p(down)), as :mod:`.ros.conversions` builds it
ZONE_PROBABILITIES_DIM = 'zone'

#: the sub-namespace of an estimator's fixed-interval smoothed estimates in a bag written by
#: ``sandwich estimate --smooth``: ``/<ns>/smoothed/state``, ``…/covariance``,
#: ``…/backlash_output`` (offline only; the live node never publishes them)
EST_SMOOTHED = 'smoothed'


def estimator_topic(node: str, name: str) -> str:
    """The absolute name of an estimator's private topic, e.g. ``/estimator/state``."""
    return f'/{node.strip("/")}/{name}'
