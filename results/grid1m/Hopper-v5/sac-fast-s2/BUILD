commit=ea34d65ea6
binary=/work/grid/runs/bin/hopper-ea34d65ea6
