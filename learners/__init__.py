from lfbl_data.errors import exit_without_working_folder

exit_without_working_folder()  # before torch loads: its libraries abort in a deleted folder
