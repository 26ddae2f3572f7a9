# The image deploy/rayjob.yaml runs: Ray's image of the pinned Ray and Python, with evoctl and JAX's CUDA plugin.
#   docker build -f deploy/Dockerfile -t REGISTRY/evoctl:0.1.0 .
FROM rayproject/ray:2.61.0-py311-gpu
COPY --chown=ray:users pyproject.toml README.md constraints.txt /home/ray/evoctl/
COPY --chown=ray:users evoctl /home/ray/evoctl/evoctl
COPY --chown=ray:users configs /home/ray/evoctl/configs
RUN pip install --no-cache-dir -c /home/ray/evoctl/constraints.txt -e "/home/ray/evoctl[gpu]"
