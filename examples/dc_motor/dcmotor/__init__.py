"""An example ncsverify user project: a DC motor speed loop over a CAN link."""
