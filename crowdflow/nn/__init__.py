"""CrowdMPM's learned parts: continuous convolution, NN_eps / NN_k, NN_alpha, the CVAE residual."""
