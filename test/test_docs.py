"""The generated and checked parts of the docs: tools.md's usage blocks, the README's figures."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / 'scripts' / f'{name}.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope='module')
def tools_doc():
    return _script('make_tools_doc')


@pytest.fixture(scope='module')
def figures():
    return _script('check_readme_figures')


def test_the_usage_blocks_of_tools_md_are_each_tools_help(tools_doc):
    # scripts/make_tools_doc.py writes them; a tool's option changed without it fails here
    text = (ROOT / 'docs' / 'tools.md').read_text()
    assert tools_doc.with_usage(text) == text
    for tool in tools_doc.helps():
        assert tools_doc.START.format(tool) in text


def test_a_usage_block_is_the_help_of_its_own_tool(tools_doc):
    text = tools_doc.with_usage((ROOT / 'docs' / 'tools.md').read_text())
    block = text.split(tools_doc.START.format('run_experiment'), 1)[1]
    block = block.split(tools_doc.END, 1)[0]
    assert block.startswith('\n```\nusage: run_experiment')
    for option in ('--study', '--cluster', '--resume', '--disturbance-feedforward'):
        assert option in block


def test_a_missing_marker_is_an_error(tools_doc):
    with pytest.raises(ValueError, match='no usage marker for run_composed'):
        tools_doc.with_usage('# tools\n')


def test_every_figure_the_readme_quotes_is_in_the_page_it_links(figures):
    assert figures.check(ROOT / 'README.md') == []


def _readme_copy(tmp_path: Path, old: str, new: str) -> Path:
    text = (ROOT / 'README.md').read_text()
    assert old in text
    (tmp_path / 'docs').symlink_to(ROOT / 'docs')
    path = tmp_path / 'README.md'
    path.write_text(text.replace(old, new, 1))
    return path


def test_a_figure_that_is_not_in_its_page_is_reported(figures, tmp_path):
    # the section V chatter as another table of another run printed it
    path = _readme_copy(tmp_path, '2.065 / 3.699', '2.12 / 3.79')
    problems = figures.check(path)
    assert len(problems) == 2, problems
    assert '2.12 is not in results.md' in problems[0]
