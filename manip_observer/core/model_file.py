"""
The identified model's file, ``MODEL.yaml``: written by ``identify_model``, read by everyone.

One loader (:func:`apply_model_file`, called by :func:`manip_observer.config.params.load_arm`) puts
a file's values into an :class:`~manip_observer.core.model.ArmModel`, so that the nodes (parameter
``model_params``), ``replay_bag`` and ``run_experiment`` (``--model-params``) agree. A file that is
unreadable, names other joints than the model's, or holds a non-physical value is refused with one
line (:class:`~manip_observer.core.model.ModelError`).

Layout (SI units; every per-joint list in the order of ``joints``)::

    format: manip_observer_model/2           # /1: the same without friction.sigmoid
    joints: [shoulder, elbow]
    links:                # the body each joint moves (fixed and locked children merged),
      shoulder:           # in that joint's frame
        mass: 17.4                          # kg
        com: [0.0987, 0.0, 0.0]             # m
        inertia: [ixx, ixy, iyy, ixz, iyz, izz]   # kg m^2, about the centre of mass
    rotor_inertia: [4.71, 0.83]             # kg m^2 (armature)
    friction:
      viscous: [27.6, 4.54]                 # N m s/rad
      coulomb: [0.0, 0.0]                   # N m
      coulomb_velocity: [0.05, 0.05]        # rad/s, v_s of tanh(v / v_s)
      offset: [0.0, 0.0]                    # N m
      stribeck:           # optional (format 2): F_e exp(-(v / v_st)^2) tanh(v / v_s)
        excess: [0.0, 0.0]                  # N m, F_e
        velocity: [0.1, 0.1]                # rad/s, v_st
      sigmoid:            # optional (format 2): Gaz et al.'s shifted sigmoid, per joint
        phi1: [0.0, 0.0]                    # N m
        phi2: [0.0, 0.0]                    # s/rad
        phi3: [0.0, 0.0]                    # rad/s
    net_weight:           # optional: per link m, m cx, m cy, m cz (kg, kg m), gravity only
      shoulder: [0.0, 0.0, 0.0, 0.0]
    torque_residual_rms: [0.5, 0.2]         # N m per joint, held-out, identified model
    # and what identify_model reports: source_bag, urdf, the filter, the base parameters,
    # the condition number, torque_residual_rms_urdf, r_squared, inertial_share (per joint,
    # null: not judged)
"""

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pinocchio as pin
import yaml

from .model import ArmModel, ModelError

FORMAT = 'manip_observer_model/2'
#: the formats read: /1 has no friction.sigmoid (a /2 file without one is the same file)
FORMATS = ('manip_observer_model/1', FORMAT)


#: kg m^2: an inertia eigenvalue or triangle-inequality slack below -this is not physical
#: (rounding in a written file is far smaller)
PHYSICAL_TOL = 1e-9


def physical_problem(mass: float, inertia: np.ndarray) -> str:
    """
    Return what makes a rigid body non-physical ('' when it is physical).

    :param mass: kg, must be > 0
    :param inertia: 3x3 kg m^2 about the centre of mass: symmetric, positive definite and
        obeying the triangle inequality (each principal moment at most the sum of the others)
    """
    if not (np.isfinite(mass) and mass > 0.0):
        return f'mass {mass:g} kg is not > 0'
    inertia = np.asarray(inertia, dtype=float)
    if not np.all(np.isfinite(inertia)):
        return 'inertia is not finite'
    eig = np.linalg.eigvalsh(0.5 * (inertia + inertia.T))
    if eig[0] <= 0.0:
        return f'inertia is not positive definite (smallest principal moment {eig[0]:.3g})'
    slack = eig[0] + eig[1] - eig[2]
    if slack < -PHYSICAL_TOL:
        return f'inertia breaks the triangle inequality ({eig[0]:.4g} + {eig[1]:.4g} < ' \
               f'{eig[2]:.4g})'
    return ''


def inertia_from_six(six: Sequence[float]) -> np.ndarray:
    """Return the 3x3 inertia of ``[ixx, ixy, iyy, ixz, iyz, izz]`` (Pinocchio's order)."""
    ixx, ixy, iyy, ixz, iyz, izz = (float(x) for x in six)
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


def six_from_inertia(m: np.ndarray) -> list:
    """Return ``[ixx, ixy, iyy, ixz, iyz, izz]`` of a 3x3 inertia."""
    return [float(m[0, 0]), float(m[0, 1]), float(m[1, 1]), float(m[0, 2]), float(m[1, 2]),
            float(m[2, 2])]


def _list(doc: dict, key: str, where: str, n: int, required: bool = True) -> Optional[list]:
    value = doc.get(key)
    if value is None:
        if required:
            raise ModelError(f'{where}: no {key}')
        return None
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ModelError(f'{where}: {key} must be a list of {n} numbers')
    try:
        out = [float(x) for x in value]
    except (TypeError, ValueError):
        raise ModelError(f'{where}: {key} holds a value that is not a number') from None
    if not np.all(np.isfinite(out)):
        raise ModelError(f'{where}: {key} holds a non-finite value')
    return out


def read_model_file(path: 'str | Path') -> dict:
    """
    Read and check the layout of a MODEL.yaml (values are checked by :func:`apply_model_file`).

    :param path: the file
    :raises ModelError: on an unreadable file, not YAML, or a wrong layout
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ModelError(f'{path}: cannot read model file ({exc.strerror})') from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError:
        raise ModelError(f'{path}: model file is not valid YAML') from None
    if not isinstance(doc, dict) or doc.get('format') not in FORMATS:
        raise ModelError(f'{path}: not a model file of identify_model (no "format: {FORMAT}")')
    joints = doc.get('joints')
    if not isinstance(joints, list) or not joints or not all(isinstance(j, str) for j in joints):
        raise ModelError(f'{path}: joints must be a list of joint names')
    if not isinstance(doc.get('links'), dict) or not isinstance(doc.get('friction'), dict):
        raise ModelError(f'{path}: links and friction sections are required')
    return doc


def apply_model_file(arm: ArmModel, path: 'str | Path') -> ArmModel:
    """
    Put a MODEL.yaml's inertials, rotor inertia, friction and net weight into ``arm``.

    Call it on a freshly built arm (before any :meth:`~ArmModel.fork`): it changes the
    Pinocchio model's link inertias in place.

    :param arm: the model built from the URDF, with the file's joints (any order)
    :param path: the MODEL.yaml
    :returns: ``arm``
    :raises ModelError: on an unreadable file, other joints than the arm's, a missing or
        non-physical value (one line naming the file and the value)
    """
    doc = read_model_file(path)
    where = str(path)
    joints = list(doc['joints'])
    if sorted(joints) != sorted(arm.joint_names):
        raise ModelError(f'{where}: identified for joints {", ".join(joints)}, but the model has '
                         f'{", ".join(arm.joint_names)}')
    order = [joints.index(name) for name in arm.joint_names]  # file index of each arm joint
    n = arm.nv
    links = doc['links']
    inertias = []
    for name in arm.joint_names:
        link = links.get(name)
        if not isinstance(link, dict):
            raise ModelError(f'{where}: no links entry for joint {name}')
        lw = f'{where}: links.{name}'
        mass = _list({'mass': [link['mass']]} if 'mass' in link else {}, 'mass', lw, 1)[0]
        com = np.array(_list(link, 'com', lw, 3))
        inertia = inertia_from_six(_list(link, 'inertia', lw, 6))
        problem = physical_problem(mass, inertia)
        if problem:
            raise ModelError(f'{lw}: not physical: {problem}')
        inertias.append(pin.Inertia(mass, com, inertia))
    ri = _list(doc, 'rotor_inertia', where, n)
    fr = doc['friction']
    fw = f'{where}: friction'
    viscous = _list(fr, 'viscous', fw, n)
    coulomb = _list(fr, 'coulomb', fw, n, required=False) or [0.0] * n
    vs = _list(fr, 'coulomb_velocity', fw, n, required=False) or [0.01] * n
    offset = _list(fr, 'offset', fw, n, required=False) or [0.0] * n
    sigmoid = fr.get('sigmoid')
    if sigmoid is not None:
        if doc['format'] != FORMAT or not isinstance(sigmoid, dict):
            raise ModelError(f'{fw}.sigmoid: needs format {FORMAT} and phi1, phi2, phi3 lists')
        sigmoid = [_list(sigmoid, key, f'{fw}.sigmoid', n) for key in ('phi1', 'phi2', 'phi3')]
    stribeck = fr.get('stribeck')
    if stribeck is not None:
        if doc['format'] != FORMAT or not isinstance(stribeck, dict):
            raise ModelError(f'{fw}.stribeck: needs format {FORMAT} and excess, velocity lists')
        stribeck = [_list(stribeck, key, f'{fw}.stribeck', n) for key in ('excess', 'velocity')]
    if min(ri) < 0.0:
        raise ModelError(f'{where}: rotor_inertia must be >= 0')
    net = doc.get('net_weight')
    net_rows = None
    if net is not None:
        if not isinstance(net, dict):
            raise ModelError(f'{where}: net_weight must map joint names to [m, m cx, m cy, m cz]')
        net_rows = np.zeros((n, 4))
        for k, name in enumerate(arm.joint_names):
            if name in net:
                net_rows[k] = _list(net, name, f'{where}: net_weight', 4)
    residual = doc.get('torque_residual_rms')
    if residual is not None:
        residual = _list(doc, 'torque_residual_rms', where, n)
    file_order = np.array(order)
    try:
        arm.set_rotor_inertia(list(np.asarray(ri)[file_order]))
        arm.set_friction(np.asarray(viscous)[file_order], np.asarray(coulomb)[file_order],
                         np.asarray(vs)[file_order], np.asarray(offset)[file_order])
        arm.set_net_weight(net_rows)
        if sigmoid is not None:
            arm.set_sigmoid_friction(*(np.asarray(row)[file_order] for row in sigmoid))
        if stribeck is not None:
            arm.set_stribeck_friction(*(np.asarray(row)[file_order] for row in stribeck))
    except ModelError as exc:
        raise ModelError(f'{where}: {exc}') from None
    for name, inertia in zip(arm.joint_names, inertias):
        arm.model.inertias[arm.model.getJointId(name)] = inertia
    arm.torque_residual_rms = None if residual is None else np.asarray(residual)[file_order]
    arm.source = f'{arm.source} + {where}'
    return arm


def model_document(arm: ArmModel, extra: Optional[dict] = None) -> dict:
    """
    Return the MODEL.yaml content of ``arm`` (its inertials, rotor inertia, friction, net weight).

    :param arm: the model
    :param extra: further keys (report: source bag, residuals, base parameters, ...)
    """
    links = {}
    for name in arm.joint_names:
        inert = arm.model.inertias[arm.model.getJointId(name)]
        links[name] = {'mass': float(inert.mass), 'com': [float(x) for x in inert.lever],
                       'inertia': six_from_inertia(np.asarray(inert.inertia))}
    doc = {
        'format': FORMAT,
        'joints': list(arm.joint_names),
        'links': links,
        'rotor_inertia': [float(x) for x in arm.rotor_inertia],
        'friction': {
            'viscous': [float(x) for x in arm.F],
            'coulomb': [float(x) for x in arm.coulomb],
            'coulomb_velocity': [float(x) for x in arm.coulomb_velocity],
            'offset': [float(x) for x in arm.offset],
        },
    }
    if arm.stribeck is not None:
        doc['friction']['stribeck'] = {key: [float(x) for x in row]
                                       for key, row in zip(('excess', 'velocity'), arm.stribeck)}
    if arm.sigmoid is not None:
        doc['friction']['sigmoid'] = {key: [float(x) for x in row]
                                      for key, row in zip(('phi1', 'phi2', 'phi3'), arm.sigmoid)}
    if arm.net_weight is not None:
        doc['net_weight'] = {name: [float(x) for x in row]
                             for name, row in zip(arm.joint_names, arm.net_weight)}
    if arm.torque_residual_rms is not None:
        doc['torque_residual_rms'] = [float(x) for x in arm.torque_residual_rms]
    doc.update(extra or {})
    return doc


def write_model_file(path: 'str | Path', doc: dict) -> None:
    """
    Write a MODEL.yaml document.

    :param path: the file
    :param doc: see :func:`model_document`
    :raises ModelError: when it cannot be written
    """
    text = '# written by identify_model (manip_observer); SI units\n' + \
        yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=99)
    try:
        Path(path).write_text(text)
    except OSError as exc:
        raise ModelError(f'{path}: cannot write model file ({exc.strerror})') from None


#: what a URDF has no field for, named in the comment and the message of :func:`write_urdf`
URDF_CANNOT_HOLD = ('rotor inertia (armature)', 'smooth Coulomb friction and its v_s',
                    'the Stribeck and sigmoid friction terms',
                    'the friction offset', 'the net weight (buoyancy)')


def write_urdf(urdf_path: 'str | Path', arm: ArmModel, out: 'str | Path') -> str:
    """
    Write a copy of a URDF with ``arm``'s identified link inertials and viscous damping.

    The body each joint moves is the joint's child link merged with the links hanging from it
    by fixed or locked joints (Pinocchio's reduced model); the identified inertial goes into the
    child link and the merged links' own inertials are removed, so that the URDF's model has the
    same bodies. An XML comment lists what a URDF cannot hold, with the identified values.

    :param urdf_path: the URDF the model was identified for
    :param arm: the identified model
    :param out: the URDF to write
    :returns: a one-line note of what the URDF does not hold (for stderr)
    :raises ModelError: on an unreadable URDF or an unwritable output
    """
    import xml.etree.ElementTree as ET
    try:
        parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
        tree = ET.parse(str(urdf_path), parser=parser)
    except (OSError, ET.ParseError) as exc:
        raise ModelError(f'{urdf_path}: cannot read URDF ({exc})') from None
    root = tree.getroot()
    joints = {j.get('name'): j for j in root.findall('joint')}
    links = {ln.get('name'): ln for ln in root.findall('link')}
    children = {}
    for j in joints.values():
        children.setdefault(j.find('parent').get('link'), []).append(j)
    estimated = set(arm.joint_names)
    for k, name in enumerate(arm.joint_names):
        joint = joints[name]
        link = links[joint.find('child').get('link')]
        inert = arm.model.inertias[arm.model.getJointId(name)]
        for old in link.findall('inertial'):
            link.remove(old)
        el = ET.SubElement(link, 'inertial')
        ET.SubElement(el, 'origin', xyz=' '.join(repr(float(x)) for x in inert.lever),
                      rpy='0 0 0')
        ET.SubElement(el, 'mass', value=repr(float(inert.mass)))
        rot = np.asarray(inert.inertia)
        ET.SubElement(el, 'inertia', ixx=repr(float(rot[0, 0])), ixy=repr(float(rot[0, 1])),
                      ixz=repr(float(rot[0, 2])), iyy=repr(float(rot[1, 1])),
                      iyz=repr(float(rot[1, 2])), izz=repr(float(rot[2, 2])))
        stack = [c for c in children.get(link.get('name'), []) if c.get('name') not in estimated]
        while stack:  # the links merged into this body
            j = stack.pop()
            merged = links[j.find('child').get('link')]
            for old in merged.findall('inertial'):
                merged.remove(old)
            stack += [c for c in children.get(merged.get('name'), [])
                      if c.get('name') not in estimated]
        dyn = joint.find('dynamics')
        if dyn is None:
            dyn = ET.SubElement(joint, 'dynamics')
        dyn.set('damping', repr(float(arm.F[k])))
    values = [f'rotor_inertia {[round(float(x), 6) for x in arm.rotor_inertia]} kg m^2',
              f'coulomb {[round(float(x), 6) for x in arm.coulomb]} N m with coulomb_velocity '
              f'{[round(float(x), 6) for x in arm.coulomb_velocity]} rad/s',
              f'offset {[round(float(x), 6) for x in arm.offset]} N m']
    if arm.net_weight is not None:
        values.append(f'net_weight {np.round(arm.net_weight, 6).tolist()} (m, m c per link)')
    note = ('identified inertials and viscous damping written; a URDF cannot hold '
            + ', '.join(URDF_CANNOT_HOLD) + ': use the MODEL.yaml for those')
    comment = ET.Comment(f' written by identify_model (manip_observer) for joints '
                         f'{", ".join(arm.joint_names)}: {note}. Not held here: '
                         + '; '.join(values) + ' ')
    root.insert(0, comment)
    try:
        tree.write(str(out), encoding='unicode', xml_declaration=True)
    except OSError as exc:
        raise ModelError(f'{out}: cannot write URDF ({exc.strerror})') from None
    return note
