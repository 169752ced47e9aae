# what sits between the companion's wrench command and the rotors in the training model:
# nothing (the controller's torque acts on the rigid body through the mixer, as on the
# evaluation plant). inner_loop=px4 for flights on PX4 in rates mode.
type: none
