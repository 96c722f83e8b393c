"""SonoRL training: SonoNet-16 Q-network, replay memory, schedules, checkpoints and the DQN.

``python -m train.dqn --help`` lists every hyperparameter (paper values as defaults).
"""
