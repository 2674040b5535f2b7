"""matcher_node --help answers with its usage instead of starting a node."""

from pv_thermal_matcher.cli.matcher_node import main


def test_help_prints_usage_and_starts_no_node(capsys):
    assert main(['--help']) == 0
    out = capsys.readouterr().out
    assert out.startswith('usage: matcher_node') and 'mcap_log_path' in out
