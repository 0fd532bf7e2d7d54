# One image for every Koi service; the command picks the service (see compose.yaml).
# Not built on the project's machines (they run no Docker engine): tests/deploy checks this file's
# content and `docker-compose config` checks compose.yaml. Build: docker compose -f deploy/compose.yaml build
FROM python:3.11-slim
WORKDIR /koi
COPY pyproject.toml README.md constraints.txt ./
COPY proto proto
COPY services services
# koi up inside the image reads the lab's processes from the same compose file
COPY deploy/compose.yaml deploy/router.json5 deploy/
ENV KOI_COMPOSE_FILE=/koi/deploy/compose.yaml
# The learning extras, so that the lab can serve a learned policy and take a hot swap. torch comes
# from PyTorch's CPU wheel index first: PyPI's torch is the multi-GB CUDA build. constraints.txt
# then pins everything else to the versions the project is tested with.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0" \
 && pip install --no-cache-dir -c constraints.txt ".[learn]"
ENTRYPOINT ["koi"]
