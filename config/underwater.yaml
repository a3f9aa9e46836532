# manip_observer: the PUMA-560 links 2-3 in sea water. An overlay of manip_observer.yaml:
#   sim_arm_node --ros-args --params-file config/manip_observer.yaml \
#       --params-file config/underwater.yaml
#   run_experiment --out DIR --params config/underwater.yaml
# (run_experiment's defaults are the paper's setup, so this file alone is the paper in water.)
# By default only the simulated arm is in water: the estimators and the controller keep the
# URDF's dry model, so the water is their model error; model_water: true gives them the water
# too (config/underwater_model.yaml). Per link = per joint of `joints` (shoulder: the
# upper arm, elbow: the forearm); points are x, y, z in the link's joint frame (x along the
# link). Units SI.
#
# How the values were chosen (typical values for a small electric sub-sea arm, not a
# measured arm):
# - water_density: sea water, about 1025 kg/m^3 (10 degrees C, 35 PSU).
# - buoyancy_volume: half the URDF's dry weight, V = m / (2 rho): 17.4 kg -> 0.00849 m^3,
#   4.8 kg -> 0.00234 m^3. Electric sub-sea arms are typically quoted by their makers with a
#   weight in water of about one half to two thirds of their weight in air (order of magnitude
#   from manufacturers' data sheets of small ROV manipulators; no one arm is meant).
# - buoyancy_center: the middle of each link's length (0.432 m and about 0.43 m), while the
#   URDF's centres of mass sit nearer the joints (the motors are dense): the buoyancy moment is
#   not simply a scaled g(q).
# - added_mass: a slender link moving broadside, a cylinder of the displaced volume, added-mass
#   coefficient 1 (the circular cylinder's, e.g. J. N. Newman, Marine Hydrodynamics, MIT Press
#   1977): m_a = rho V = 8.7 kg and 2.4 kg, lumped at the centre of buoyancy.
# - drag_quadratic: Morison's drag term (J. R. Morison et al., The force exerted by surface
#   waves on piles, 1950), d_q = rho C_d A / 2 with the dimensionless C_d = 1.0 (a circular
#   cylinder in cross-flow at Re 1e4-1e5; typical link values range 0.3-1.6, e.g. S. F. Hoerner,
#   Fluid-Dynamic Drag, 1965) and A = the frontal area of that cylinder (diameter 0.158 m and
#   0.083 m): 35 and 18 N s^2/m^2. Note: these are the dimensional coefficients; the
#   dimensionless C_d is what lies in 0.3-1.6.
# - drag_point: the distributed drag of a link rotating about its joint, lumped at one point:
#   the point r with r^3 = L^3 / 4 gives the same quadratic torque, r = 0.63 L = 0.27 m.
# - drag_linear: skin friction, small next to the quadratic term above about 0.1 m/s; an order
#   of magnitude choice (linear and quadratic damping of the same order at 0.1 m/s), in the
#   spirit of the ROV damping models of T. I. Fossen, Handbook of Marine Craft Hydrodynamics
#   and Motion Control, Wiley 2011. Underwater-manipulator hydrodynamics of this form were
#   validated by T. W. McLain and S. M. Rock (IJRR 1998).
/**:
  ros__parameters:
    # the water: the simulated arm's, and with model_water: true (e.g. an overlay file, or
    # -p model_water:=true) the observer's and controller's model's too
    model_water: false
    water_density: 1025.0                         # kg/m^3
    buoyancy_volume: [0.00849, 0.00234]           # m^3 per link: half the dry weight
    buoyancy_center: [0.216, 0.0, 0.0, 0.215, 0.0, 0.0]   # m, x y z per link
    added_mass: [8.7, 2.4]                        # kg per link (rho V, coefficient 1)
    drag_linear: [3.5, 1.8]                       # N s/m per link
    drag_quadratic: [35.0, 18.0]                  # N s^2/m^2 per link (C_d = 1.0)
    drag_point: [0.272, 0.0, 0.0, 0.271, 0.0, 0.0]       # m, x y z per link
sim_arm:
  ros__parameters:
    # Hz: half the dry 1500 (still a common multiple of 150 and 250) to keep an 11 s offline
    # run under a second with the water's forces; measured: every metric of the paper's study
    # within 1e-9 of the seed spread dry, within 0.03 of it in water (README, the arm in water)
    physics_rate: 750.0
