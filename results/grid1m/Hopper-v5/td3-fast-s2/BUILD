commit=e1dc10e103
binary=/work/grid/runs/bin/hopper-e1dc10e103
