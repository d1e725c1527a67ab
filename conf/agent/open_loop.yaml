# Open loop: the DM stays flat (all commands zero).
name: open_loop
