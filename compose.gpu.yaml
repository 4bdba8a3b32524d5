# The detector on an NVIDIA GPU: an override of compose.yaml (or of compose.detector.yaml).
#
#   docker compose -f compose.yaml -f compose.gpu.yaml --profile sim up
#
# The host needs the NVIDIA driver (CUDA 13: driver 580 or newer) and the NVIDIA Container
# Toolkit (nvidia-ctk runtime configure --runtime=docker). trepang-ml's torch is the CUDA build
# (the wheel .venv has), so the image is the same; TREPANG_DETECTOR_GPUS picks how many GPUs
# each replica reserves (a number, or all).
services:
  detector:
    image: ${TREPANG_ML_IMAGE:-trepang-ml:latest}
    environment:
      TREPANG_DETECTOR_DEVICE: cuda
      NVIDIA_DRIVER_CAPABILITIES: compute,utility
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: ${TREPANG_DETECTOR_GPUS:-1}
              capabilities: [gpu]
