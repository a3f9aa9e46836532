# manip_observer: the arm in water, modelled. An overlay of config/underwater.yaml: the
# observer's and controller's model carries the same water as the simulated arm (added mass in
# H and C, buoyancy in g, the drag in psi and the feed-forward):
#   run_experiment --out DIR --params config/underwater.yaml --params config/underwater_model.yaml
/**:
  ros__parameters:
    model_water: true
