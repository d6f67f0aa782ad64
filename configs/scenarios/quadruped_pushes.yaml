# The quadruped's scenarios (pushes, holes) live in the system; the signals are zero. count = directions x durations x impulses + 4 x holes.
kind: quadruped_pushes
count: 20
