# CPU image by default; for CUDA: docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 -t vfm .
# Installs exactly requirements.txt, as `make install` does (torch==2.13.0 from the chosen index).
# The digest of the python:3.11-slim index as pinned in two unrelated public Dockerfiles (Docker Hub and
# its ECR mirror); Docker cannot run on the machines this kit was built on, so it was not pulled here.
FROM python:3.11-slim@sha256:9c900dea9e8fb7e16277c179b555cc72d29a352dbc33cff48ad5a0412fd5bfc7
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 MPLBACKEND=Agg
WORKDIR /kit
COPY requirements.txt .
RUN pip install --no-cache-dir --extra-index-url ${TORCH_INDEX} -r requirements.txt
COPY vfm.py Makefile ./
COPY configs configs
ENTRYPOINT ["python", "vfm.py"]
CMD ["--help"]
