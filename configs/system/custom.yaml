# Your own system (docs/tutorials/own_robot.md, docs/concepts/runs.md): a factory function returning a closed-loop system.
#   python train.py system=custom system.factory=my_pkg.my_module:factory '+system.params.k=30'
#   python train.py system=custom system.factory=my_pkg.my_module:factory 'system.params={k: 30, b: 2}'
name: custom
factory: ???   # package.module:function (installed, or found on PYTHONPATH)
params: {}     # keyword arguments of the factory
