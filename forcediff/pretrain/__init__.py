"""Pre-training of the policy's encoders on simulated frames and contacts (``forcediff-pretrain``)."""
