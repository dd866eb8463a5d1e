# Logging of train.py, eval.py and the collection CLI: the console shows "[logger] message",
# <run dir>/<job>.log (train.log, eval.log, collect.log) the same lines with time
# and level. Progress bars (tqdm) go to the console only.
version: 1
formatters:
  console:
    format: "[%(name)s] %(message)s"
  file:
    format: "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: console
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: file
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
loggers:
  OpenGL:          # PyOpenGL's start-up notice
    level: WARNING
disable_existing_loggers: false
