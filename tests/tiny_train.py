"""The smallest box-lift training config, for the tests that run the train CLI: 4 steps a world an
iteration, 8-step episodes, a checkpoint every iteration, one torch thread (as every test has)."""


def write_tiny_config(tmp_path, max_iterations=1, eval_interval=0, num_envs=2):
    path = tmp_path / "tiny.toml"
    path.write_text(f"""
name = "tiny"
task = "box_lift"
max_iterations = {max_iterations}
torch_threads = 1
[model]
hidden_dims = [16, 16]
[runner]
num_steps_per_env = 4
eval_interval = {eval_interval}
eval_steps = 8
save_interval = 1
[runner.ppo]
num_mini_batches = 2
num_learning_epochs = 2
[task_config.env]
num_envs = {num_envs}
episode_length = 8
""")
    return path
