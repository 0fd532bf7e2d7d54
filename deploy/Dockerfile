# One image for every Koi service; the command picks the service (see compose.yaml).
FROM python:3.11-slim
WORKDIR /koi
COPY pyproject.toml README.md ./
COPY proto proto
COPY services services
RUN pip install --no-cache-dir .
ENTRYPOINT ["koi"]
