"""The EchoP model, one module per paper concept, in the order of the paper's Fig. 2.

``backbone`` (ResNet + FPN) turns the six images into features, ``bev_encoder`` (BEVFormer: temporal and
spatial cross-attention, on ``deformable_attention``) lifts them into the dense BEV, ``scene_tokens`` (SSR's
command gate and TokenLearner) compresses it, ``planner`` decodes the waypoints, ``world_model`` (MLN,
self-attention, TokenFuser) predicts a BEV from tokens and a trajectory, and ``echop`` assembles them with
the Current -> Future -> Current cycle. ``layers`` holds the shared attention block, ``ego_mlp`` the
ego-status baseline, ``ground_appearance`` the optional label-free BEV loss and ``winograd`` the CPU
inference convolution.
"""
