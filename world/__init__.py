"""The parts of the UR7e world that sim_ur7e.py assembles (UR7eEnv itself lives there):

    scene.py          the scene as MJCF (arm, gripper, blocks, basket, cameras); DH kinematics and IK
    scripted.py       the scripted expert that makes the demonstrations, and its episode loop
    tasks.py          what each task says, its vocabulary and seed ranges; the chain world's symbolic model
    perturbations.py  LIBERO-Plus's seven perturbation dimensions, their train and test ranges

Each file imports only the ones above it in the order perturbations -> scene -> tasks -> scripted,
and none imports sim_ur7e.py or the models.
"""
