# CPU image by default; for CUDA: docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 -t vfm .
# Installs exactly requirements.txt, as `make install` does (torch==2.13.0 from the chosen index).
FROM python:3.11-slim
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 MPLBACKEND=Agg
WORKDIR /kit
COPY requirements.txt .
RUN pip install --no-cache-dir --extra-index-url ${TORCH_INDEX} -r requirements.txt
COPY vfm.py Makefile ./
COPY configs configs
ENTRYPOINT ["python", "vfm.py"]
CMD ["--help"]
