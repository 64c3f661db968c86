"""`--policy-option NAME=VALUE` of `vitreo train act|diffusion`: an unknown field, or a value that does not
parse as the field's type, is refused by name before lerobot-train starts (not with pages of its usage, or
after it has run for half a minute with an error naming no field)."""

import pytest

from vitreo.cli import main


def check_policy_options(policy, options):
    from vitreo.train.lerobot_train import check_policy_options as check

    check(policy, options)


def _train_act(tmp_path, capsys, option, policy="act"):
    out = tmp_path / "run"
    # no dataset needed: the options are checked first (a missing one would be the next error)
    rc = main(["train", policy, "--dataset", str(tmp_path / "ds"), "--out", str(out), "--steps", "5",
               "--policy-option", option])
    err = capsys.readouterr().err.strip().splitlines()
    assert not out.exists()
    return rc, err


def test_an_unknown_field_is_refused_naming_it_and_the_valid_ones(tmp_path, capsys):
    rc, err = _train_act(tmp_path, capsys, "nonsense=3")
    assert rc == 2 and len(err) == 1, err
    assert "--policy-option nonsense: not a field of LeRobot's ACTConfig" in err[0]
    assert "dim_model" in err[0] and "chunk_size" in err[0]  # the valid names are listed


def test_a_misspelt_field_gets_the_close_name(tmp_path, capsys):
    rc, err = _train_act(tmp_path, capsys, "dim_modl=64")
    assert rc == 2 and len(err) == 1 and "did you mean dim_model?" in err[0], err


def test_a_value_of_the_wrong_type_is_refused_naming_the_field(tmp_path, capsys):
    rc, err = _train_act(tmp_path, capsys, "dim_model=abc")
    assert rc == 2 and len(err) == 1, err
    assert "--policy-option dim_model=abc: ACTConfig.dim_model is int" in err[0]


def test_diffusion_options_are_checked_against_its_own_config(tmp_path, capsys):
    rc, err = _train_act(tmp_path, capsys, "dim_model=64", policy="diffusion")  # an ACT field
    assert rc == 2 and len(err) == 1 and "not a field of LeRobot's DiffusionConfig" in err[0], err
    with pytest.raises(ValueError, match=r"DiffusionConfig\.down_dims is tuple\[int, \.\.\.\]"):
        check_policy_options("diffusion", ["down_dims=abc"])


@pytest.mark.parametrize("option", ["device=cuda", "input_features={}"])
def test_a_field_vitreo_sets_itself_is_refused(option):
    with pytest.raises(ValueError, match="set by vitreo itself"):
        check_policy_options("act", [option])


def test_valid_options_pass():
    check_policy_options("act", ["dim_model=64", "optimizer_lr=3e-4", "use_vae=false", "temporal_ensemble_coeff=null",
                                 "chunk_size=1", "n_action_steps=1"])
    check_policy_options("diffusion", ["down_dims=[64,128]", "crop_shape=null", "drop_n_last_frames=0"])


def test_options_the_policy_configuration_refuses_together_are_named():
    """Each value of its type, but not together: LeRobot's ACTConfig refuses more action steps than its chunk
    (lerobot-train said only "Couldn't instantiate class ACTConfig", twice); its reason comes at once."""
    with pytest.raises(ValueError, match=r"n_action_steps=500: LeRobot's ACTConfig refuses it: The chunk size is "
                                         r"the upper bound .* Got 500 for `n_action_steps` and 100"):
        check_policy_options("act", ["n_action_steps=500"])
    with pytest.raises(ValueError, match="chunk_size=1: LeRobot's ACTConfig refuses it"):
        check_policy_options("act", ["chunk_size=1"])  # its n_action_steps stays at 100
