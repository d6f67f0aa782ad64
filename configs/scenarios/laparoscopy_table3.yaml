# The seven scenarios of paper Table III: noise sin(50t), disturbances sin(2t), reference sin(3t) and their combinations.
kind: laparoscopy_table3
count: 7
