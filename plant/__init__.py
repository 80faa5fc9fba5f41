"""Plant models of the DLR Experimental Running Gear: parameters, nonlinear and linear models,
eigenvalue analysis, integration and frequency response.

The models are those of Schwarz, Heckmann, Keck, "Different Models of a Scaled
Experimental Running Gear for the DLR RailwayDynamics Library", Modelica Conference
2015 (the paper; equation and figure numbers in this package are its). SI units
throughout. The closed loop of plant and controller is in roller_rig.control.closedloop.
"""
