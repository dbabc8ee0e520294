"""The README's usage example runs as written, and its quick-start commands are what CI runs."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _readme():
  with open(os.path.join(ROOT, "README.md")) as fh:
    return fh.read()


def test_readme_python_example_runs(capsys):
  blocks = re.findall(r"```python\n(.*?)```", _readme(), re.S)
  assert blocks, "README has no python example"
  for code in blocks:
    exec(compile(code, "README.md", "exec"), {})
  assert "(1, 6, 256)" in capsys.readouterr().out


def test_quick_start_is_two_commands_and_ci_runs_the_test_command():
  quick = _readme().split("## Quick start", 1)[1].split("\n## ", 1)[0]
  commands = re.findall(r"```bash\n(.*?)```", quick, re.S)
  assert len(commands) == 2
  test_cmd = re.search(r"python -m pytest[^\n`]*", commands[1]).group(0)
  with open(os.path.join(ROOT, ".ci", "run")) as fh:
    assert test_cmd in fh.read()
