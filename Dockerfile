# One image for every Pomona service; the service is chosen by the container's command
# (see docker-compose.yml). Build for GPU perception with:
#   docker build --build-arg TORCH_SPEC="torch==2.13.0" --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
FROM python:3.11-slim-bookworm

ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX="https://download.pytorch.org/whl/cpu"

RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libosmesa6 libusb-1.0-0 libgl1 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN pip install --no-cache-dir --index-url "$TORCH_INDEX" "$TORCH_SPEC"
COPY pyproject.toml README.md ./
COPY pomona ./pomona
COPY common ./common
COPY services ./services
COPY sim ./sim
COPY bench ./bench
COPY models ./models
COPY deploy ./deploy
RUN pip install --no-cache-dir ".[realsense]"

ENV MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa PYTHONUNBUFFERED=1
CMD ["pomona", "--help"]
