"""walker_dynamics.optional: a missing optional library is one line saying how to get it."""
import pytest

from walker_dynamics.optional import MissingOptionalLibraryError, require


def test_a_missing_library_is_one_line_naming_the_install_and_the_alternative():
    with pytest.raises(MissingOptionalLibraryError) as raised:
        require('walker_no_such_module', 'plots', '--no-plots', package='walker-plots')
    assert str(raised.value) == 'plots need walker_no_such_module: pip install walker-plots, or --no-plots'
    assert raised.value.name == 'walker_no_such_module'


def test_an_installed_library_passes():
    assert require('json', 'parsing') is None
