"""
The package's parameters outside ROS: the YAML file read by replay_bag and run_experiment.

The file has the layout of a ROS 2 parameter file; a node's parameters are the shared ``/**``
keys overlaid by its own section. Defaults are the package's ``config/manip_observer.yaml``.
"""

import math
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import yaml

from .paths import default_params, default_urdf
from .tables import (ANY_NODE, check_section, default, GUARDS, NODES, OBSERVER, ParamError,
                     SHARED)
from ..core.hydro import HydroParams, model_in_water
from ..core.model import ArmModel, ModelError
from ..core.model_file import apply_model_file, read_model_file
from ..estimators import estimator_settings, ESTIMATORS, Setting
from ..runtime.pipeline import Guards, PipelineSettings


#: PUMA-560 links 2-3 defaults that only apply to the shipped URDF
PUMA_ROTOR_INERTIA = {'shoulder': 4.71, 'elbow': 0.83}  # kg m^2, im1 and im2


#: the PUMA's per-joint lists of the package's parameter file; on another arm they are ignored
#: (see :func:`per_joint_or_default`)
PUMA_GAINS = (20.0, 30.0)      # 1/s, K of the observer and a of the filter
PUMA_KP = (100.0, 500.0)       # N m/rad
PUMA_KD = (55.0, 48.0)         # N m s/rad
PUMA_GOAL = (1.0, 1.5)         # rad
#: the live loop's K_p and K_d on the shipped PUMA (the paper's elbow gains leave its loop 9 ms
#: of delay margin with filtered differentiation, 25 ms with the observer; these 50 and 79 ms:
#: runtime.loop_margin); the paper's are in config/paper.yaml for the reproduction
LIVE_KP = (100.0, 120.0)       # N m/rad
LIVE_KD = (55.0, 18.0)         # N m s/rad
#: rad/s and damping ratio of each joint's loop by default on any other arm
LIVE_BANDWIDTH = 8.0
LIVE_DAMPING = 0.8
PUMA_INITIAL = (0.0, 0.0)      # rad, rad/s


class ConfigError(ValueError):
    """A parameter file or value that cannot be used; the message is one line."""


def gains_key(estimator: str) -> str:
    """Return the observer-section key of ``estimator``'s gains (``gains`` for the paper's)."""
    cls = ESTIMATORS.get(estimator)
    return cls.gain_key if cls is not None else 'gains'


def gains_keys() -> list:
    """Return the observer-section keys of the registered estimators' gains, sorted."""
    return sorted({cls.gain_key for cls in ESTIMATORS.values()})


def option_keys() -> list:
    """Return the observer-section keys of the registered estimators' own options."""
    gains = set(gains_keys())
    return [s.name for s in estimator_settings() if not s.shared and s.name not in gains]


def _option_value(setting: Setting, value: Any) -> Any:
    # a parameter's value as its estimator option (its type checked; the file's own lines)
    name = setting.name
    if setting.kind == 'bool':
        if not isinstance(value, bool):
            raise ConfigError(f'{name}: expected true or false, got {value!r}')
        return value
    if setting.kind in ('double', 'integer'):
        kind = float if setting.kind == 'double' else int
        try:
            return kind(value)
        except (TypeError, ValueError):
            raise ConfigError(f'{name}: not a number ({value!r})') from None
    if setting.choices and value not in setting.choices:
        raise ConfigError(f'{name}: expected one of {", ".join(setting.choices)}, '
                          f'got {value!r}')
    return value


def estimator_options(estimator: str, params: dict) -> dict:
    """
    Return the estimator's own settings from a node's parameters (shared keys merged in).

    The settings are the class's ``OPTIONS``: each parameter the section sets, checked for
    its type, under the estimator's keyword; the rest keep the estimator's defaults.

    :param estimator: the estimator's name
    :param params: the parameters, e.g. :func:`node_params` of ``observer``
    :raises ConfigError: on a value of the wrong type
    """
    out = {}
    for setting in getattr(ESTIMATORS.get(estimator), 'OPTIONS', ()):
        value = params.get(setting.name)
        if value is not None:
            out[setting.option] = _option_value(setting, value)
    return out


#: the observer-section keys of the pipeline's guards besides GUARDS (the node's own time-outs)
PIPELINE_GUARD_KEYS = ('effort_timeout', 'stuck_timeout')


def _number(section: Mapping[str, Any], key: str, table, kind=float):
    value = section.get(key)
    if value is None:
        value = default(table, key)
    try:
        return kind(value)
    except (TypeError, ValueError):
        raise ConfigError(f'{key}: not a number ({value!r})') from None


def pipeline_settings(arm: ArmModel, section: Mapping[str, Any], *,
                      estimator: Optional[str] = None, gains: Optional[Sequence[float]] = None,
                      effort_source: Optional[str] = None,
                      unsafe: bool = False) -> PipelineSettings:
    """
    Return the pipeline's settings from a parameter section: the one way from settings to it.

    ``observer_node`` (its declared parameters), ``replay_bag`` and ``tune_estimator`` (the
    file's observer section, options over it) and ``run_experiment`` (its set-up) all call this,
    so the estimator, its gains and options, the guards, ``max_gap``, ``sample_period`` and
    ``effort_source`` mean the same in each. A key the section lacks takes its table default.

    :param arm: the model (the PUMA's per-joint gains of the package's file apply to it only)
    :param section: the observer's parameters, shared keys merged in
    :param estimator: overrides the section's ``estimator``
    :param gains: override the section's gains of the estimator (its unit)
    :param effort_source: overrides the section's ``effort_source``
    :param unsafe: skip the gains' stability check (studies of unstable settings only)
    :raises ConfigError: on a value of the wrong type
    """
    name = str(estimator or section.get('estimator') or default(OBSERVER, 'estimator'))
    key = gains_key(name)
    if gains is None:
        configured = section.get(key)
        if key == 'gains':
            gains = per_joint_or_default(configured, arm.nv, PUMA_GAINS)
        else:
            gains = list(configured) if configured else None
    sigma_deg = _number(section, 'position_noise_stddev_deg', SHARED)   # degrees
    guard_keys = [p.name for p in GUARDS if p.name != 'max_velocity'] + list(PIPELINE_GUARD_KEYS)
    kinds = {'reacquire_samples': int}
    values = {k: _number(section, k, GUARDS if k in {p.name for p in GUARDS} else OBSERVER,
                         kinds.get(k, float)) for k in guard_keys}
    max_velocity = section.get('max_velocity')
    guards = Guards(noise_stddev=math.radians(sigma_deg),
                    max_velocity=list(max_velocity) if max_velocity else None, **values)
    return PipelineSettings(
        estimator=name, gains=gains, options=estimator_options(name, section), guards=guards,
        max_gap=_number(section, 'max_gap', OBSERVER),
        period=_number(section, 'sample_period', SHARED),
        effort_source=str(effort_source or section.get('effort_source')
                          or default(OBSERVER, 'effort_source')),
        unsafe=unsafe)


def load_params(path: Optional['str | Path'] = None) -> dict:
    """
    Read a parameter file into ``{node_name: {parameter: value}}``, shared keys merged in.

    Each node's section is checked against its table (:mod:`manip_observer.config.tables`),
    as the node itself would check it.

    :param path: the YAML file; default the package's own
    :raises ConfigError: on a missing or malformed file
    """
    path = Path(path) if path else default_params()
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read parameter file ({exc.strerror})') from None
    try:
        doc = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark else ''
        raise ConfigError(f'{path}: not valid YAML{where}') from None
    if not isinstance(doc, dict):
        raise ConfigError(f'{path}: expected a mapping of node names to ros__parameters')
    nodes = {}
    for name, section in doc.items():
        params = (section or {}).get('ros__parameters', {}) if isinstance(section, dict) else None
        if not isinstance(params, dict):
            raise ConfigError(f'{path}: section {name!r} has no ros__parameters mapping')
        nodes[str(name).lstrip('/')] = params
    shared = nodes.pop('**', {})
    merged = {name: {**shared, **params} for name, params in nodes.items()}
    merged['**'] = dict(shared)
    for name, values in merged.items():
        table = ANY_NODE if name == '**' else NODES.get(name)
        if table is not None:
            try:
                check_section(table, values)
            except ParamError as exc:
                raise ConfigError(f'{exc} ({path}, section {name})') from None
    return merged


def load_params_files(paths: Sequence['str | Path']) -> dict:
    """
    Read parameter files in order into one ``{node_name: {parameter: value}}``.

    A later file's value wins, as with repeated ``--params-file`` of a node: an overlay (e.g.
    config/underwater.yaml) after its base. Each file is checked as :func:`load_params` does.

    :param paths: the YAML files, at least one
    :raises ConfigError: on a missing or malformed file
    """
    merged: dict = {}
    for path in paths:
        params = load_params(path)
        for name in set(merged) | set(params):
            merged[name] = {**node_params(merged, name), **node_params(params, name)}
    return merged


def node_params(params: dict, node: str) -> dict:
    """Return the parameters of ``node`` (the shared keys when it has no section)."""
    return dict(params.get(node, params.get('**', {})))


def is_shipped_urdf(urdf_path: str) -> bool:
    """Return whether ``urdf_path`` names the shipped PUMA URDF ('' does)."""
    if not urdf_path:
        return True
    try:
        return Path(urdf_path).resolve() == default_urdf().resolve()
    except FileNotFoundError:
        return False


def load_arm(urdf_path: str = '', joints: Optional[Sequence[str]] = None,
             rotor_inertia: Optional[Sequence[float]] = None,
             model_params: str = '', description: str = '',
             description_is_arm: bool = False,
             water: Optional[HydroParams] = None) -> ArmModel:
    """
    Build the arm model the way every executable does.

    The PUMA's rotor inertia (shoulder 4.71, elbow 0.83) is the default on the shipped URDF only,
    matched by joint name; on any other URDF an unset rotor inertia, or the PUMA's own values
    carried over from the package's parameter file, mean zero.

    :param urdf_path: a URDF file; '' for the shipped PUMA-560 links 2-3
    :param joints: the estimated joints; default every movable joint of the URDF
    :param rotor_inertia: kg m^2 per joint or one for all
    :param model_params: a MODEL.yaml of ``identify_model`` ('' = the URDF's own values): its
        inertials, rotor inertia (which then override ``rotor_inertia``), friction and net
        weight; without ``joints`` its joints are the model's
    :param description: the URDF as text (a ``robot_description``), used instead of
        ``urdf_path``; then ``urdf_path``'s URDF is the arm's own, and a description with more
        movable joints than it (a gripper) needs ``joints``. The shipped URDF's text is the
        shipped URDF (its PUMA defaults apply)
    :param description_is_arm: ``description`` is the whole arm, all its movable joints (the
        /robot_description topic with no ``urdf_path``)
    :param water: the model in this water (``model_water``: :func:`~..core.hydro.model_in_water`)
    :raises ModelError: on an unusable URDF, joint list, rotor inertia or model file, or a
        ``water`` without any term
    """
    doc = None
    if model_params:
        doc = read_model_file(model_params)
        joints = joints or doc['joints']
    path = default_urdf() if not urdf_path else Path(urdf_path)
    if description and description.strip() == default_urdf().read_text().strip():
        description, path, urdf_path = '', default_urdf(), ''
    shipped = is_shipped_urdf(urdf_path) and not description
    ri = [float(x) for x in rotor_inertia] if rotor_inertia is not None else []
    try:
        if description:
            arm = ArmModel.from_urdf_string(description, joints or None, None,
                                            source='robot_description')
            if not joints and not description_is_arm:
                own = ArmModel.from_urdf(path).joint_names
                if len(arm.joint_names) > len(own):
                    raise ModelError(
                        f'robot_description: {len(arm.joint_names)} movable joints '
                        f'({", ".join(arm.joint_names)}), more than the {len(own)} of '
                        f'{path.name}, the arm: set joints to the arm joints')
        else:
            arm = ArmModel.from_urdf(path, joints or None, None)
    except ModelError as exc:
        if doc is None or joints is not doc['joints']:
            raise
        raise ModelError(f'{model_params}: identified for joints {", ".join(doc["joints"])}, '
                         f'which the URDF does not match ({exc})') from None
    if tuple(ri) == tuple(PUMA_ROTOR_INERTIA.values()):
        ri = []  # the package's PUMA default, not a value chosen for this joint list
    if shipped and not ri:
        ri = [PUMA_ROTOR_INERTIA[name] for name in arm.joint_names]
    arm.set_rotor_inertia(ri)
    if doc is not None:
        apply_model_file(arm, model_params)
    if water is not None:
        arm = model_in_water(arm, water)
    return arm


def controller_defaults(arm: ArmModel) -> tuple:
    """
    Return the default K_p (N m/rad), K_d (N m s/rad) and goal (rad) of eq. (6) for ``arm``.

    The live PUMA values (:data:`LIVE_KP`, :data:`LIVE_KD`) on the shipped URDF. On any other
    arm each joint's loop gets the bandwidth :data:`LIVE_BANDWIDTH` and damping ratio
    :data:`LIVE_DAMPING` at its lightest effective inertia m over the joint range, K_p = m w^2,
    K_d = 2 zeta m w, and no goal (hold the start position: ``()``): the live loop then takes
    44 ms of extra delay or more with the observer and filtered_diff at their default gains and
    kalman at S >= 30 (the UR5's and the Panda's; runtime.loop_margin); kalman's default S = 1
    is for replay (3 ms there: refused live).
    """
    if is_shipped_urdf(arm.source) and arm.joint_names == ['shoulder', 'elbow']:
        return LIVE_KP, LIVE_KD, PUMA_GOAL
    inv = np.array([np.diag(np.linalg.inv(arm.inertia(q))) for q in arm.configurations(16)])
    m = 1.0 / inv.max(axis=0)   # kg m^2, each joint's lightest effective inertia
    w, zeta = LIVE_BANDWIDTH, LIVE_DAMPING
    return (tuple(float(x) for x in np.round(m * w * w, 3)),
            tuple(float(x) for x in np.round(2.0 * zeta * m * w, 3)), ())


def per_joint_or_default(values: Optional[Sequence[float]], n: int,
                         puma_default: Sequence[float]) -> Optional[list]:
    """
    Return ``values`` unless they are the PUMA's per-joint default applied to another arm.

    :param values: the configured list
    :param n: the arm's joint count
    :param puma_default: the PUMA value of the package's parameter file
    :returns: the list, or None to let the consumer use its own default
    """
    if values is None or len(values) == 0:
        return None
    values = [float(v) for v in values]
    if len(values) != n and len(values) == len(puma_default) \
            and np.allclose(values, puma_default):
        return None
    return values


__all__ = ['ConfigError', 'ModelError', 'load_params', 'node_params', 'load_arm',
           'per_joint_or_default', 'is_shipped_urdf', 'controller_defaults', 'gains_key',
           'estimator_options', 'gains_keys', 'option_keys', 'pipeline_settings']
