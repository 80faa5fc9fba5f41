"""Plant models of the DLR Experimental Running Gear: parameters, nonlinear and linear models,
eigenvalue analysis, integration, closed-loop simulation and frequency response."""
